"""Every Config key with its meaning and bounds, from the key's own declaration (``config.key``): the text of
``visionpad config show`` and of docs/configuration.md (``python -m visionpad.config_doc > docs/configuration.md``;
a test keeps the file equal to this output)."""

from __future__ import annotations

from dataclasses import fields

from visionpad.config import LOSS_PRESETS, PRESETS, Config, RENAMED, make_config


def meaning(f) -> str:
    """A key's meaning; for ``task``, with the tasks the registry holds (``visionpad.train.tasks``, read without
    importing any task)."""
    if f.name != "task":
        return f.metadata["doc"]
    from visionpad.train.tasks import task_names

    return f"{f.metadata['doc']}: {' | '.join(task_names())}"


def bounds(f) -> str:
    """The declared bounds of a key, in words ("" when it has none beyond its type)."""
    m = f.metadata
    parts = [f">= {m['at_least']}" if m["at_least"] is not None else "", f"> {m['above']}" if m["above"] is not None
             else "", " | ".join(m["choices"]) if m["choices"] else "", f"in {m['within']}" if m["within"] else "",
             (m["check"].__doc__ or "") if m["check"] else ""]
    return "; ".join(p for p in parts if p)


def _by_section() -> dict[str, list]:
    out: dict[str, list] = {}
    for f in fields(Config):
        out.setdefault(f.metadata["section"], []).append(f)
    return out


def describe(cfg: Config) -> str:
    """Lines ``key = value  # meaning``, grouped by section, for ``visionpad config show``."""
    lines, values = [], cfg.to_dict()
    for section, fs in _by_section().items():
        lines += ["", f"# {section}"]
        lines += [f"{f.name} = {values[f.name]!r}  # {meaning(f)}" for f in fs]
    return "\n".join(lines).strip("\n")


def markdown() -> str:
    """docs/configuration.md: every key by section with its cpu-tiny default, the other presets' values, bounds."""
    presets = {p: make_config(p).to_dict() for p in PRESETS}
    out = ["# Configuration", "",
           "Generated from the key declarations in `visionpad/config.py` (`python -m visionpad.config_doc`). Every key "
           "is a `key=value` override of `visionpad pretrain`, `finetune` and `config show`; unknown keys are errors "
           "that suggest close names; the resolved config is saved with every run (`RUN/config.json`).", "",
           "Presets: " + ", ".join(f"`{p}`" for p in PRESETS) + ". Loss presets (`--loss-preset`): " +
           "; ".join(f"`{n}` " + ", ".join(f"{k}={v}" for k, v in d.items()) for n, d in LOSS_PRESETS.items()) + ".",
           "", "Renamed keys (still read, with a one-line notice): " +
           ", ".join(f"`{old}` -> `{new}`" for old, new in RENAMED.items()) + ".", ""]
    for section, fs in _by_section().items():
        out += [f"## {section}", "", "| key | cpu-tiny | light | paper | bounds | meaning |", "|---|---|---|---|---|---|"]
        for f in fs:
            vals = [f"`{presets[p][f.name]!r}`" for p in ("cpu-tiny", "light", "paper")]
            doc = meaning(f).replace("|", "\\|")
            out.append(f"| `{f.name}` | " + " | ".join(vals) + f" | {bounds(f).replace('|', '/')} | {doc} |")
        out.append("")
    return "\n".join(out)


if __name__ == "__main__":
    print(markdown())
