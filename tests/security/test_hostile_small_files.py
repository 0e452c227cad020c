"""The smaller files of someone else's dataroot and shards: a map expansion JSON and a splits.json are opened by the
dataroot files' rule (inside the root, regular, at most their kind's bytes) before they are parsed; the default
staging folder of an object-store ``--out`` is this user's own or refused; strings of an index.json are shown with
terminal control characters escaped."""

import json
import os
import shutil

import pytest

from visionpad.cli.main import main as cli_main
from visionpad.prep import PrepError, PrepOptions, run_prep
from visionpad.shards.errors import SplitError


@pytest.fixture
def dataroot(synth_root, tmp_path):
    root = tmp_path / "root"
    shutil.copytree(synth_root, root)
    return root


def _map_json(root):
    return sorted((root / "maps" / "expansion").glob("*.json"))[0]


def test_a_map_expansion_larger_than_its_kind_allows_is_refused_before_it_is_parsed(dataroot, tmp_path, monkeypatch):
    from visionpad import safe_files

    size = _map_json(dataroot).stat().st_size
    monkeypatch.setitem(safe_files.MAX_BYTES, "map expansion", size - 1)   # as a 2 GB file is against 1 GiB
    with pytest.raises(PrepError, match=r"\.json: \d+ bytes, more than a map expansion may hold"):
        run_prep(PrepOptions(dataroot=str(dataroot), out=str(tmp_path / "o"), workers=1))
    monkeypatch.undo()
    run_prep(PrepOptions(dataroot=str(dataroot), out=str(tmp_path / "o2"), workers=1))


def test_a_map_expansion_linked_out_of_the_dataroot_is_refused(dataroot, tmp_path):
    m = _map_json(dataroot)
    elsewhere = tmp_path / "elsewhere.json"
    shutil.move(m, elsewhere)
    os.symlink(elsewhere, m)
    with pytest.raises(PrepError, match="a link to .* outside the root"):
        run_prep(PrepOptions(dataroot=str(dataroot), out=str(tmp_path / "o"), workers=1))
    s = run_prep(PrepOptions(dataroot=str(dataroot), out=str(tmp_path / "o2"), workers=1, follow_links=True))
    assert s["keyframes"] > 0


def test_a_splits_file_larger_than_its_kind_allows_is_refused_before_it_is_read(tmp_path, monkeypatch):
    from visionpad import safe_files
    from visionpad.shards.splits import read_splits_file

    p = tmp_path / "v1.0-mine" / "splits.json"
    p.parent.mkdir()
    p.write_text(json.dumps({"train": ["scene-0001"], "val": ["scene-0002"]}))
    assert read_splits_file(p) == {"train": ["scene-0001"], "val": ["scene-0002"]}
    monkeypatch.setitem(safe_files.MAX_BYTES, "splits", p.stat().st_size - 1)
    with pytest.raises(SplitError, match="more than a splits may hold"):
        read_splits_file(p)
    monkeypatch.undo()
    os.remove(p)
    os.mkfifo(p)                                  # a FIFO would block the read for ever
    with pytest.raises(SplitError, match="not a regular file"):
        read_splits_file(p)


def test_the_default_staging_folder_is_this_users_own(tmp_path, monkeypatch):
    from visionpad.prep.run import _output_folder

    monkeypatch.setenv("VISIONPAD_CACHE", str(tmp_path / "cache"))
    opt = PrepOptions(dataroot="unused", out="s3://bucket/shards")
    out = _output_folder(opt, "bucket/shards", out_local=False)
    assert (out.stat().st_mode & 0o777) == 0o700 and (out.parent.stat().st_mode & 0o777) == 0o700
    os.chmod(out.parent, 0o777)                   # someone could plant done-records there: refused
    with pytest.raises(PrepError, match="prep staging folder .*others can write it"):
        _output_folder(opt, "bucket/shards", out_local=False)
    os.chmod(out.parent, 0o700)
    os.chmod(out, 0o775)
    with pytest.raises(PrepError, match="prep staging folder .*others can write it"):
        _output_folder(opt, "bucket/shards", out_local=False)
    # a staging folder the user names is theirs: not checked
    mine = tmp_path / "mine"
    mine.mkdir(mode=0o777)
    os.chmod(mine, 0o777)
    assert _output_folder(PrepOptions(dataroot="unused", out="s3://bucket/shards", staging=str(mine)),
                          "bucket/shards", out_local=False) == mine


def test_strings_of_an_index_are_shown_with_terminal_controls_escaped(shards, tmp_path, capsys):
    folder = tmp_path / "shards"
    shutil.copytree(shards, folder)
    idx = json.loads((folder / "index.json").read_text())
    idx["map"]["locations"] = ["\x1b]0;owned\x07\x1b[2J" + idx["map"]["locations"][0]]
    (folder / "index.json").write_text(json.dumps(idx))
    assert cli_main(["shards", "info", str(folder)]) == 0
    out = capsys.readouterr().out
    assert "\x1b" not in out and "\x07" not in out and "\\x1b]0;owned\\x07\\x1b[2J" in out
