"""The typed index.json: what the writer writes is what readers read, and a malformed one is one error naming the
field, from the library and from every command that opens shards."""

import copy
import json
import shutil

import pytest

from visionpad.cli.main import main
from visionpad.config import make_config
from visionpad.datasets.source import ShardSource
from visionpad.shards.errors import ShardError
from visionpad.shards.index import ShardIndex, read_index
from visionpad.train import build
from visionpad.train.checkpoint import save_checkpoint


def test_the_typed_index_reads_back_what_prep_wrote_key_for_key(shards):
    raw = json.loads((shards / "index.json").read_text())
    idx = read_index(shards)
    assert idx.to_json() == raw and list(idx.to_json()) == list(raw)  # same keys, same order
    assert json.dumps(idx.to_json(), indent=1) + "\n" == (shards / "index.json").read_text()  # the writer's bytes
    assert idx.num_images == sum(sh.files["cams"].rows for sh in idx.shards) > 0
    assert len(idx.fingerprint) == 16 and idx.fingerprint == ShardSource(str(shards), verify="size").fingerprint


def _paths(obj, prefix=""):
    """Every field path of a JSON object (lists through their first element)."""
    if isinstance(obj, dict):
        for k, v in obj.items():
            p = f"{prefix}.{k}" if prefix else k
            yield p, v
            if k != "options":  # a free-form record of the prep options
                yield from _paths(v, p)
    elif isinstance(obj, list) and obj and isinstance(obj[0], (dict, list)):
        yield from _paths(obj[0], f"{prefix}[0]")


def _edit(obj, path, fn):
    keys = path.replace("[0]", ".0").split(".")
    parent = obj
    for k in keys[:-1]:
        parent = parent[int(k)] if k.isdigit() else parent[k]
    fn(parent, int(keys[-1]) if keys[-1].isdigit() else keys[-1])


def test_every_missing_or_ill_typed_field_is_one_error_naming_it(shards, tmp_path):
    raw = json.loads((shards / "index.json").read_text())
    paths = [p for p, _ in _paths(raw)]
    assert "shards[0].files.cams.sha256" in paths and "source.version" in paths
    for path, value in _paths(raw):
        # by value; not an index; optional
        if path in ("schema_version", "shards", "source.split", "occupancy", "map", "cams_meta"):
            continue
        missing, wrong = copy.deepcopy(raw), copy.deepcopy(raw)
        _edit(missing, path, lambda parent, k: parent.pop(k))
        _edit(wrong, path, lambda parent, k: parent.__setitem__(k, True if isinstance(value, str) else "x"))
        optional = path in ("map.contour",)   # absent from indexes written before it existed
        if optional:
            assert ShardIndex.from_json(missing, "index.json").map.contour is None
        for bad, word in ((wrong, "expected"),) if optional else ((missing, "is missing"), (wrong, "expected")):
            with pytest.raises(ShardError) as e:
                ShardIndex.from_json(bad, "index.json")
            msg = str(e.value)
            assert "\n" not in msg and path in msg and word in msg, (path, msg)
    neg = copy.deepcopy(raw)
    neg["shards"][0]["files"]["cams"]["bytes"] = -1
    with pytest.raises(ShardError, match=r"shards\[0\].files.cams.bytes: expected an integer >= 0, got -1"):
        ShardIndex.from_json(neg, "index.json")


def test_a_valid_json_that_is_not_an_index_is_one_line_from_every_command(shards, tmp_path, capsys):
    bad = tmp_path / "bad"
    shutil.copytree(shards, bad)
    (bad / "index.json").write_text('{"schema_version": "visionpad-shards/3", "shards": [{"name": 3}]}')
    cfg = make_config("cpu-tiny")
    ck = tmp_path / "untrained.pt"
    save_checkpoint(ck, {"model": build.pretrain_model(cfg).state_dict(), "config": cfg.to_dict()})
    for argv in (["shards", "verify", str(bad)], ["shards", "info", str(bad)], ["shards", "dump", str(bad)],
                 ["render", "--checkpoint", str(ck), "--shards", str(bad), "--out", str(tmp_path / "r")],
                 ["evaluate", "--checkpoint", str(ck), "--shards", str(bad)],
                 ["pretrain", "--shards", str(bad), "--out", str(tmp_path / "p")]):
        rc = main(argv)
        out = capsys.readouterr()
        lines = [ln for ln in (out.err + out.out).strip().splitlines() if ln.strip()]
        assert rc in (1, 2), argv
        assert "Traceback" not in out.err and "KeyError" not in out.err, argv
        assert any("shards[0].name: expected a string, got int 3" in ln for ln in lines), (argv, lines)


def test_malformed_index_is_one_error(shards, tmp_path):
    bad = tmp_path / "bad"
    shutil.copytree(shards, bad)
    for text, msg in (('{"schema_version": "visionpad-shards/3", "shards": ', "not valid JSON"),
                      ("[1, 2]", "not a shard index"), ('{"schema_version": "visionpad-shards/3"}', "not a shard index")):
        (bad / "index.json").write_text(text)
        with pytest.raises(ShardError, match=msg):
            ShardSource(str(bad))
