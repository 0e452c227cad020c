"""Shard folders from someone else, second pass: ``shards dump`` reads a table only after the reader's checks, an
index.json is refused by its size and value count before it is parsed, and the neighbour links of the cams table
are names like the other name columns (each refused within the documented memory bound)."""

import json
import os

import pytest

from visionpad.shards.errors import ShardError

from .hostile import copy_shards, ipc_bytes, peak_rss_mb, read_table, republish, rewrite, with_column
from .test_hostile_shards import MEMORY_SLACK_MB, peak_of_open, refused

DUMP = """
import os, sys
from visionpad.shards.dump import dump_jsonl
try:
    print("dumped", dump_jsonl({folder!r}, open(os.devnull, "w")))
except Exception as e:
    print(type(e).__name__, str(e)[:200])
"""


@pytest.fixture
def hostile(shards, tmp_path, monkeypatch):
    from visionpad.shards import verify as v

    monkeypatch.setenv("VISIONPAD_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr(v, "_VERIFIED", {})
    monkeypatch.setattr(v, "_VERIFIED_NEW", set())
    return copy_shards(shards, tmp_path / "shards")


def test_dump_refuses_a_compressed_table_before_reading_it(shards, hostile, tmp_path):
    t = read_table(hostile)
    bomb = with_column(t.slice(0, 1), "jpeg", [bytes(256 << 20)])
    republish(hostile, 0, "cams", ipc_bytes(bomb.replace_schema_metadata(t.schema.metadata), compression="zstd"), 1)
    env = {**os.environ, "VISIONPAD_CACHE": str(tmp_path / "c1")}
    clean, said = peak_rss_mb(DUMP.format(folder=str(shards)), env)
    bad, said_bad = peak_rss_mb(DUMP.format(folder=str(hostile)), {**env, "VISIONPAD_CACHE": str(tmp_path / "c2")})
    assert said.startswith("dumped") and said_bad.startswith("ShardError") and "compressed body" in said_bad, said_bad
    assert bad < clean + MEMORY_SLACK_MB, (bad, clean)
    # and a table whose bytes no longer match index.json
    from visionpad.shards.dump import dump_jsonl

    p = hostile / json.loads((hostile / "index.json").read_text())["shards"][1]["files"]["cams"]["file"]
    data = bytearray(p.read_bytes())
    data[len(data) // 2] ^= 1
    p.write_bytes(bytes(data))
    clean_t = read_table(shards)  # shard 0 clean again (from the untouched folder: ``t`` maps the rewritten file)
    republish(hostile, 0, "cams", ipc_bytes(clean_t), clean_t.num_rows)
    with pytest.raises(ShardError, match="sha256 does not match"):
        dump_jsonl(str(hostile), open(os.devnull, "w"))


@pytest.mark.parametrize("what", ["bytes", "values"])
def test_an_index_is_refused_before_it_is_parsed(shards, hostile, tmp_path, what):
    if what == "bytes":  # larger than any shard index
        (hostile / "index.json").write_bytes(b'{"shards": [' + b"{}," * (6 << 20) + b"{}]}")
    else:  # under the byte cap, yet millions of objects once parsed
        (hostile / "index.json").write_bytes(b'{"shards": [' + b"{}," * (4 << 20) + b"{}]}")
    msg = refused(hostile, "more than" if what == "bytes" else "JSON values, more than a shard index holds")
    assert "index.json" in msg
    clean, _ = peak_of_open(shards, tmp_path / "c1")
    bad, said = peak_of_open(hostile, tmp_path / "c2")
    assert said.startswith("ShardError"), said
    assert bad < clean + MEMORY_SLACK_MB, (bad, clean)


@pytest.mark.parametrize("column", ["prev_token", "next_token"])
def test_a_neighbour_link_is_a_name_or_empty(shards, hostile, tmp_path, column):
    rewrite(hostile, lambda t: with_column(t, column, ["x" * (8 << 20)] + t.column(column).to_pylist()[1:]))
    msg = refused(hostile, f"column {column}: 'xxxx")
    assert "is not a name" in msg
    clean, _ = peak_of_open(shards, tmp_path / "c1")
    bad, said = peak_of_open(hostile, tmp_path / "c2")
    assert said.startswith("ShardError") and bad < clean + MEMORY_SLACK_MB, (bad, clean, said)
    # the links of a clean table, "" at the scenes' ends included, pass the same check
    from visionpad.datasets import AdjacentFrameDataset

    assert len(AdjacentFrameDataset(str(shards), shuffle=False, offsets=())) > 0


def test_no_command_prints_the_credentials_of_a_uri(shards, tmp_path, capsys):
    """Every line the command line prints goes through one redaction: errors, log lines, success lines."""
    from visionpad.cli.main import main
    from visionpad.safe_paths import redact_text

    assert redact_text("cannot open s3://u:TOPSECRET@h/b/index.json, nor s3://b/p?secret_key=TOPSECRET") == \
        "cannot open s3://<redacted>@h/b/index.json, nor s3://b/p?<redacted>"
    uri = "s3://bucket/prefix?secret_key=TOPSECRET&access_key=AKIASECRET&endpoint_override=127.0.0.1:9&scheme=http"
    for argv in (["shards", "verify", uri], ["shards", "dump", uri],
                 ["evaluate", "--task", "detection", "--checkpoint", str(tmp_path / "none.pt"), "--shards", uri],
                 ["prep", "--dataroot", str(tmp_path / "nosuch"), "--out", uri]):
        main(argv)
        said = capsys.readouterr()
        assert "TOPSECRET" not in said.out + said.err and "AKIASECRET" not in said.out + said.err, argv


def test_no_extra_or_build_floor_admits_a_release_with_a_known_hole():
    import tomllib
    from pathlib import Path

    from packaging.requirements import Requirement

    py = tomllib.loads((Path(__file__).parents[2] / "pyproject.toml").read_text())
    extras = {e: {Requirement(d).name: Requirement(d).specifier for d in ds}
              for e, ds in py["project"]["optional-dependencies"].items()}
    build = {Requirement(d).name: Requirement(d).specifier for d in py["build-system"]["requires"]}
    assert "2.42.1" not in extras["ray"]["ray"] and "2.43.0" in extras["ray"]["ray"]      # CVE-2025-1979
    assert not any(v in extras["test"]["ray"] for v in ("2.40.0", "2.42.1"))
    assert "69.5.1" not in build["setuptools"] and "70.0.0" in build["setuptools"]        # CVE-2024-6345


def _deflated_torch_file(tmp_path, nbytes: int) -> bytes:
    """A torch.save archive of one zero tensor of ``nbytes``, its entries re-written DEFLATE-compressed."""
    import io
    import zipfile

    import torch

    buf = io.BytesIO()
    torch.save({"stem.0.weight": torch.zeros(nbytes // 4)}, buf)
    out = io.BytesIO()
    with zipfile.ZipFile(io.BytesIO(buf.getvalue())) as src, zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as dst:
        for info in src.infolist():
            dst.writestr(info.filename, src.read(info.filename))
    return out.getvalue()


def test_a_compressed_torch_archive_is_refused_before_it_is_inflated(tmp_path):
    import hashlib

    import torch

    from visionpad.model.backbone_weights import BackboneInitError, read_state_dict
    from visionpad.train.checkpoint import MAGIC, ResumeError, load_checkpoint

    payload = _deflated_torch_file(tmp_path, 64 << 20)
    assert len(payload) < 1 << 20  # 64 MB of tensor in well under 1 MB
    assert torch.load(__import__("io").BytesIO(payload), weights_only=True)["stem.0.weight"].numel() == 16 << 20
    bb = tmp_path / "convnext.pth"
    bb.write_bytes(payload)
    with pytest.raises(BackboneInitError, match="compressed entr"):
        read_state_dict(bb)
    ck = tmp_path / "last.pt"
    ck.write_bytes(MAGIC + hashlib.sha256(payload).hexdigest().encode() + b"\n" + payload)
    with pytest.raises(ResumeError, match="compressed entr"):
        load_checkpoint(ck)


def test_a_checkpoint_whose_config_asks_for_a_huge_model_is_refused_before_it_is_built(tmp_path):
    from visionpad.config import ConfigError, make_config
    from visionpad.train.checkpoint import save_checkpoint
    from visionpad.train.encoder_init import InitError, load_trained

    cfg = make_config("cpu-tiny").to_dict()
    huge = tmp_path / "huge.pt"
    save_checkpoint(huge, {"model": {}, "config": {**cfg, "backbone_dims": [4096, 4096, 4096, 4096]}})
    with pytest.raises(InitError, match="describes a model of .* parameters, its weights hold 0"):
        load_trained(huge, "pretrain")
    grid = tmp_path / "grid.pt"
    save_checkpoint(grid, {"model": {}, "config": {**cfg, "grid_dims": [4096, 4096, 64]}})
    with pytest.raises(ConfigError, match="saved config: config key 'grid_dims' must be .* at most"):
        load_trained(grid, "pretrain")
    typed = tmp_path / "typed.pt"
    save_checkpoint(typed, {"model": {}, "config": {**cfg, "voxel_channels": "32"}})
    with pytest.raises(ConfigError, match="saved config: config key 'voxel_channels' expects int"):
        load_trained(typed, "pretrain")


@pytest.mark.parametrize("planted", ["eval_detection_val", "tensorboard", "validation"])
def test_a_run_folders_own_subfolder_planted_as_a_link_is_refused(det_shards, tmp_path, planted):
    """A stranger's run folder: evaluation, its TensorBoard events and validation write into RUN/<folder>, which is
    refused as a link (nothing is written through it)."""
    import shutil

    from tests.train.test_finetune import TINY
    from visionpad.cli.main import main
    from visionpad.config import make_config
    from visionpad.train.finetune import run_finetune
    from visionpad.train.run_folder import LinkedFolder

    run = tmp_path / "run"
    base = TINY + ["task=detection", "init=scratch", "train_split=train"]
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (elsewhere / "keep.txt").write_text("not the run's")
    if planted == "validation":  # a run started in a folder that came with the link
        run.mkdir()
        (run / planted).symlink_to(elsewhere)
        cfg = make_config("cpu-tiny", base + ["max_steps=2", "eval_every=1", "eval_max_samples=1"])
        with pytest.raises(LinkedFolder, match="validation: a symbolic link"):
            run_finetune(cfg, str(det_shards), str(run))
    else:  # a finished run of someone else's, evaluated here
        run_finetune(make_config("cpu-tiny", base + ["max_steps=1"]), str(det_shards), str(run))
        if (run / planted).is_dir():
            shutil.rmtree(run / planted)
        (run / planted).symlink_to(elsewhere)
        rc = main(["evaluate", "--task", "detection", "--checkpoint", str(run / "checkpoints" / "last.pt"), "--shards",
                   str(det_shards), "--split", "val"])
        assert rc == 2
    assert sorted(p.name for p in elsewhere.iterdir()) == ["keep.txt"]


def test_a_shard_file_replaced_after_it_was_verified_is_checked_again_when_it_is_opened(hostile):
    """A folder someone else can write: a shard file swapped (a new file renamed over it) after the reader verified
    it is hashed again on the next open, and refused; an untouched one is opened on its verdict."""
    from visionpad.datasets import AdjacentFrameDataset

    ds = AdjacentFrameDataset(str(hostile), shuffle=False)
    next(iter(ds))
    idx = json.loads((hostile / "index.json").read_text())
    victim = hostile / idx["shards"][1]["files"]["cams"]["file"]
    data = bytearray(victim.read_bytes())
    data[len(data) // 2] ^= 1
    swap = victim.with_name(victim.name + ".new")
    swap.write_bytes(bytes(data))
    os.replace(swap, victim)
    ds.src.drop_handles()                 # as a new loader worker, or the next epoch's
    ds.src.reader(0)                      # unchanged: opened
    with pytest.raises(ShardError, match=r"sha256 does not match index.json \(it changed after it was checked\)"):
        ds.src.reader(1)
    # the same bytes put back (a new inode, a new ctime): hashed again and accepted
    data[len(data) // 2] ^= 1
    swap.write_bytes(bytes(data))
    os.replace(swap, victim)
    r, _ = ds.src.reader(1)
    assert r.num_record_batches > 0
