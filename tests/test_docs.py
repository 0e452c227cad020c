"""The front page and the docs: every relative link resolves (file and anchor), every `visionpad ...` command in a
shell block parses with the real CLI, the generated pages are what their generators write, and the README stays a
front page."""

import re
import shlex
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md")), *sorted((ROOT / "benchmarks").rglob("*.md"))]
LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")
FENCE = re.compile(r"^```(\w*)\n(.*?)^```", re.S | re.M)


def anchors(page: Path) -> set[str]:
    """GitHub's heading anchors of a page: lower case, punctuation dropped, spaces as hyphens, repeats numbered."""
    seen, out = {}, set()
    text = FENCE.sub("", page.read_text())
    for h in re.findall(r"^#{1,6} (.+)$", text, re.M):
        slug = re.sub(r"[^\w\- ]", "", h.strip().lower()).replace(" ", "-")
        n = seen.get(slug, 0)
        seen[slug] = n + 1
        out.add(slug if n == 0 else f"{slug}-{n}")
    return out


def links(page: Path):
    text = FENCE.sub("", page.read_text())
    for target in LINK.findall(text):
        if not re.match(r"^[a-z]+://|^mailto:", target):
            yield target


def test_there_are_pages_and_links():
    assert len(PAGES) > 15 and sum(len(list(links(p))) for p in PAGES) > 50


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_relative_link_resolves(page):
    broken = []
    for target in links(page):
        path, _, anchor = target.partition("#")
        dest = (page.parent / path).resolve() if path else page
        if not dest.exists():
            broken.append(target)
        elif anchor and dest.suffix == ".md" and anchor not in anchors(dest):
            broken.append(target)
    assert not broken, broken


def commands(page: Path):
    """Every `visionpad ...` command line of the page's shell blocks (continuations joined, comments dropped)."""
    for lang, body in FENCE.findall(page.read_text()):
        if lang not in ("bash", "sh", "shell", ""):
            continue
        for line in body.replace("\\\n", " ").splitlines():
            line = line.split(" #", 1)[0].strip()
            # the example task of adding-a-task.md exists only where tests/train/test_adding_a_task.py writes it
            if line.startswith("visionpad ") and "--task crowd" not in line:
                yield line


def test_every_documented_command_parses():
    from visionpad.cli.main import _command_of, build_parser

    found, bad = 0, []
    for page in PAGES:
        for line in commands(page):
            argv = shlex.split(line)[1:]
            found += 1
            try:
                build_parser(_command_of(argv)).parse_args(argv)
            except SystemExit:
                bad.append(f"{page.relative_to(ROOT)}: {line}")
    assert found > 20 and not bad, bad


def test_the_generated_pages_are_up_to_date():
    from visionpad.cli.reference import markdown

    assert (ROOT / "docs" / "cli.md").read_text() == markdown(), "regenerate: python -m visionpad.cli.reference > docs/cli.md"


def test_the_readme_is_a_front_page():
    text = (ROOT / "README.md").read_text()
    assert len(text.splitlines()) <= 200
    for page in ("docs/cli.md", "docs/configuration.md", "docs/adding-a-task.md", "benchmarks/results/README.md"):
        assert f"]({page}" in text, page
    from visionpad.train.tasks import task_names

    for name in task_names():  # the task table names every registered task
        assert f"| `{name}` |" in text, name


def _groups(sub, argv):
    """(option groups: each flag with its values, positionals in order) of a subcommand's arguments."""
    options, positionals, i = [], [], 0
    while i < len(argv):
        tok = argv[i]
        if tok.startswith("-") and "=" not in tok:
            a = sub._option_string_actions[tok]
            n = 0 if a.nargs == 0 else 1 if a.nargs is None else a.nargs
            options.append(argv[i:i + 1 + n])
            i += 1 + n
        else:
            (options if tok.startswith("-") else positionals).append([tok] if tok.startswith("-") else tok)
            i += 1
    return options, positionals


def _reversed_keeping_repeats(sub, options):
    """The option groups reversed, except that a repeatable option's groups (``--shards A --shards B``: the first is
    the first stream) keep their order among themselves."""
    import argparse

    backwards = list(reversed(options))
    dest = lambda g: sub._option_string_actions[g[0]].dest
    for d in {dest(g) for g in options if isinstance(sub._option_string_actions[g[0]], argparse._AppendAction)}:
        slots = [i for i, g in enumerate(backwards) if dest(g) == d]
        for i, g in zip(slots, [g for g in options if dest(g) == d]):
            backwards[i] = g
    return backwards


def test_every_documented_command_parses_the_same_with_its_arguments_in_any_order():
    import argparse

    from visionpad.cli.main import build_parser, parse

    checked = 0
    for page in PAGES:
        for line in commands(page):
            argv = shlex.split(line)[1:]
            command, rest = argv[0], argv[1:]
            sub = next(a for a in build_parser(command)._actions
                       if isinstance(a, argparse._SubParsersAction)).choices[command]
            if any(isinstance(a, argparse._SubParsersAction) for a in sub._actions):
                continue  # config show: a subcommand of a subcommand keeps its order
            want = vars(parse(argv)[1])
            options, positionals = _groups(sub, rest)
            backwards = _reversed_keeping_repeats(sub, options)
            orders = [[*positionals, *[t for g in options for t in g]],           # overrides first
                      [*[t for g in backwards for t in g], *positionals],          # options reversed, overrides last
                      [t for pair in zip(positionals + [None] * len(options), options + [None] * len(positionals))
                       for item in pair if item is not None for t in (item if isinstance(item, list) else [item])]]
            for order in orders:
                assert vars(parse([command, *order])[1]) == want, (page.name, line, order)
            checked += 1
    assert checked > 15


NUMBER = re.compile(r"(?<![\w.])\d+(?:[.,]\d+)*(?:-\d+(?:\.\d+)*)?(?:x| %)?")


def section(page: Path, anchor: str) -> str:
    """The text under the heading whose anchor is ``anchor`` up to the next heading of its level or above (the whole
    page without an anchor)."""
    text = FENCE.sub("", page.read_text())
    if not anchor:
        return text
    seen, start, level = {}, None, None
    for m in re.finditer(r"^(#{1,6}) (.+)$", text, re.M):
        slug = re.sub(r"[^\w\- ]", "", m.group(2).strip().lower()).replace(" ", "-")
        n = seen.get(slug, 0)
        seen[slug] = n + 1
        if start is not None and len(m.group(1)) <= level:
            return text[start:m.start()]
        if start is None and (slug if n == 0 else f"{slug}-{n}") == anchor:
            start, level = m.end(), len(m.group(1))
    assert start is not None, (page, anchor)
    return text[start:]


def test_every_headline_figure_is_on_the_results_section_it_links_to():
    """Each number of the README's headline table (values, ratios, ranges, percentages) is written in a section its
    row links to (every link names its section): a figure on the front page is one that its results section holds."""
    text = (ROOT / "README.md").read_text()
    table = text.split("## Headline figures", 1)[1].split("\n\n|", 1)[1].split("\n\n", 1)[0]
    rows = [r for r in table.splitlines()[2:] if r.startswith("|")]
    assert len(rows) >= 8
    missing = []
    for row in rows:
        cells = [c.strip() for c in row.strip("|").split("|")]
        answer, targets = cells[1], LINK.findall(cells[-1])
        assert targets and all("#" in t for t in targets), row
        held = "".join(section(ROOT / t.partition("#")[0], t.partition("#")[2]) for t in targets)
        missing += [(targets, num) for num in NUMBER.findall(answer) if num not in held]
    assert not missing, missing
