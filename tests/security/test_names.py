"""Names from someone else's tables are refused for what makes them unsafe as a path component (a separator, '..',
NUL, a control character, length), not for spaces or non-ASCII letters: a dataroot with Lyft Level 5's own values
(location 'Palo Alto', 64-hex tokens) converts, its map file looked up under that name (Lyft ships no map
expansion, which the devkit knows only for the nuScenes locations: it is listed as missing); hostile names are still
refused."""

import json
import re
import shutil

import pytest

from visionpad.prep import PrepError, PrepOptions, run_prep
from visionpad.safe_paths import is_name
from visionpad.shards.index import read_index

LYFT_LOCATION = "Palo Alto"  # the log.location of every Lyft Level 5 scene
LYFT_TOKEN = "b98a05255ba2632e957884758cb31f0e6fcc8d3cd6ee76b6d0ba55b72f08fc54"  # a sample token of its tables


def test_the_rule_names_what_is_unsafe():
    for ok in (LYFT_LOCATION, LYFT_TOKEN, "scene-0001", "CAM_FRONT_ZOOMED", "Zürich-Süd", "boston-seaport"):
        assert is_name(ok), ok
    for bad in ("../x", "a/b", "a\\b", "x\x00y", "x\x1b[31my", "tab\there", "..", ".", ".hidden", "", "n" * 129):
        assert not is_name(bad), bad


def _with_lyft_names(synth_root, root):
    shutil.copytree(synth_root, root)
    v = root / "v1.0-mini"
    for p in v.glob("*.json"):  # every 32-hex token as a 64-hex one, references kept consistent
        p.write_text(re.sub(r'"([0-9a-f]{32})"', r'"\1\1"', p.read_text()))
    logs = json.loads((v / "log.json").read_text())
    old = {lg["location"] for lg in logs}
    for lg in logs:
        lg["location"] = LYFT_LOCATION
    (v / "log.json").write_text(json.dumps(logs))
    for loc in old:  # Lyft's dataroots have no map expansion
        (root / "maps" / "expansion" / f"{loc}.json").unlink(missing_ok=True)
    return root


def test_lyfts_own_names_convert(synth_root, tmp_path):
    root = _with_lyft_names(synth_root, tmp_path / "lyft")
    out = tmp_path / "shards"
    s = run_prep(PrepOptions(dataroot=str(root), out=str(out), workers=1))
    idx = read_index(out)
    assert s["images"] > 0 and all(len(t) == 64 for sh in idx.shards for t in sh.scenes)
    assert s["map_keyframes"] == 0 and idx.map.missing == (f"maps/expansion/{LYFT_LOCATION}.json",)
    from visionpad.datasets import AdjacentFrameDataset

    ds = AdjacentFrameDataset(str(out), shuffle=False, offsets=())
    assert len(ds) > 0


@pytest.mark.parametrize("location", ["../x", "a/b", "x\x00y", "x\x1b[2Jy"])
def test_hostile_locations_are_still_refused(synth_root, tmp_path, location):
    root = tmp_path / "root"
    shutil.copytree(synth_root, root)
    logs = json.loads((root / "v1.0-mini" / "log.json").read_text())
    logs[0]["location"] = location
    (root / "v1.0-mini" / "log.json").write_text(json.dumps(logs))
    with pytest.raises(PrepError, match="log location: .* is not a name"):
        run_prep(PrepOptions(dataroot=str(root), out=str(tmp_path / "s"), workers=1))
