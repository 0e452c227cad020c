"""Every Config key with its meaning, read from the comments beside the fields in ``config.py`` (one source)."""

from __future__ import annotations

import inspect
import re

from visionpad.config import Config

_FIELD = re.compile(r"^    (\w+): [\w\[\], |]+ = .*?(?:\s+#\s?(.*))?$")
_CONTINUED = re.compile(r"^\s{5,}#\s?(.*)$")
_SECTION = re.compile(r"^    #\s?(.*)$")


def field_docs() -> list[tuple[str, str, str]]:
    """(section, key, meaning) per Config field, in declaration order."""
    out, section, last = [], "", None
    for line in inspect.getsource(Config).splitlines():
        m = _FIELD.match(line)
        if m:
            last = [section, m.group(1), (m.group(2) or "").strip()]
            out.append(last)
            continue
        c = _CONTINUED.match(line)
        if c and last is not None:
            last[2] = (last[2] + " " + c.group(1).strip()).strip()
            continue
        s = _SECTION.match(line)
        if s:
            section, last = s.group(1).strip(), None
    return [tuple(x) for x in out]


def describe(cfg: Config) -> str:
    """Lines ``key = value  # meaning``, grouped by section, for ``visionpad config show``."""
    lines, section = [], None
    values = cfg.to_dict()
    for sec, key, doc in field_docs():
        if sec != section:
            section = sec
            lines += ["", f"# {sec}"] if sec else []
        v = values[key]
        lines.append(f"{key} = {v!r}" + (f"  # {doc}" if doc else ""))
    return "\n".join(lines).strip("\n")
