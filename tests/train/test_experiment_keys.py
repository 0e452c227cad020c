"""Every cached piece of the experiment is keyed by what made it (``train.data_efficiency.keys``): the code
version follows the sources, a folder or JSON made under another key is made again, and a fine-tune's key follows
its config, its starting checkpoint's bytes and its shards, and nothing else."""

import dataclasses
import json
import shutil
import sys

import pytest

from visionpad.train.data_efficiency import ExperimentOptions
from visionpad.train.data_efficiency import keys
from visionpad.train.data_efficiency.runner import finetune_jobs


def test_the_code_version_follows_every_source_file(tmp_path, monkeypatch):
    pkg = tmp_path / "fakepkg"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "sub" / "op.cpp").write_text("int f() { return 1; }")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(keys, "PACKAGES", ("fakepkg",))
    keys.code_version.cache_clear()
    first = keys.code_version()
    (pkg / "sub" / "op.cpp").write_text("int f() { return 2; }")
    keys.code_version.cache_clear()
    assert keys.code_version() != first
    (pkg / "sub" / "op.cpp").write_text("int f() { return 1; }")
    keys.code_version.cache_clear()
    assert keys.code_version() == first
    keys.code_version.cache_clear()
    sys.modules.pop("fakepkg", None)


def test_a_piece_made_under_another_key_is_made_again(tmp_path):
    folder = tmp_path / "run"
    folder.mkdir()
    (folder / "old.pt").write_text("from an earlier toolkit, no key")
    keys.keep_folder_of(folder, "k1")
    assert not (folder / "old.pt").exists() and keys.folder_made_by(folder) == "k1"
    (folder / "last.pt").write_text("an interrupted start of k1")
    keys.keep_folder_of(folder, "k1")
    assert (folder / "last.pt").exists()  # kept: it resumes
    keys.keep_folder_of(folder, "k2")
    assert not (folder / "last.pt").exists() and keys.folder_made_by(folder) == "k2"

    calls = []
    make = lambda: calls.append(1) or {"x": len(calls)}  # noqa: E731
    path = tmp_path / "score.json"
    assert keys.keyed_json(path, "a", make)["x"] == 1
    assert keys.keyed_json(path, "a", make)["x"] == 1 and len(calls) == 1   # read back
    assert keys.keyed_json(path, "b", make)["x"] == 2                        # another key: made again
    path.write_text(json.dumps({"x": 9}))                                      # a JSON of an earlier toolkit
    assert keys.keyed_json(path, "b", make)["x"] == 3


def test_a_fine_tunes_key_follows_its_config_checkpoint_and_shards(shards, tmp_path):
    opt = ExperimentOptions(out=str(tmp_path / "de"), fractions=(0.5, 1.0), seeds=(0,), arms=("gs", "scratch"))
    ck = tmp_path / "pt.pt"
    ck.write_bytes(b"weights 1")
    jobs = lambda o, c=ck, s=shards: {(j["fraction"], j["init"]): j["key"]  # noqa: E731
                                     for j in finetune_jobs(o, tmp_path, s, {"pretrained": c})}
    base = jobs(opt)
    assert base == jobs(opt) and len(set(base.values())) == 4
    # another override: every fine-tune's key changes
    other = jobs(dataclasses.replace(opt, finetune_overrides=opt.finetune_overrides + ("det_hidden=8",)))
    assert all(other[k] != base[k] for k in base)
    # the pre-trained checkpoint's bytes: the arm's keys change, scratch's do not
    ck.write_bytes(b"weights 2")
    again = jobs(opt)
    assert all((again[k] != base[k]) == (k[1] == "pretrained") for k in base)
    # the same scenes prepared again into other bytes: every key changes
    copy = tmp_path / "shards2"
    shutil.copytree(shards, copy)
    idx = json.loads((copy / "index.json").read_text())
    idx["shards"][0]["files"]["cams"]["sha256"] = "0" * 64
    (copy / "index.json").write_text(json.dumps(idx))
    moved = jobs(opt, ck, copy)
    assert all(moved[k] != again[k] for k in base)


@pytest.mark.parametrize("name", ["a/b", "scratch", "pretrained", "u24-100", ""])
def test_arm_names_that_cannot_name_a_run_are_refused(name):
    from visionpad.train.data_efficiency.runner import check_options

    with pytest.raises(ValueError, match="arm"):
        check_options(ExperimentOptions(arms=("scratch",), arm_specs=((name, "x.pt"),)))
