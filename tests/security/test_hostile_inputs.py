"""A dataroot, an Occ3D labels.npz, a run folder and caches prepared by someone else: nothing is read outside the
dataroot, nothing written outside the output folder or through a planted link, nothing allocated before its size is
checked, no planted cache entry is believed, and no credential is written down."""

import io
import json
import os
import shutil
import zipfile

import numpy as np
import pytest

from .hostile import peak_rss_mb

SECRET = b"the publisher's private key"


@pytest.fixture
def dataroot(synth_root, tmp_path):
    root = tmp_path / "root"
    shutil.copytree(synth_root, root, symlinks=True)
    (tmp_path / "outside.jpg").write_bytes(SECRET)
    return root


@pytest.mark.parametrize("name", ["../outside.jpg", "{abs}", "samples/../../outside.jpg"])
def test_prep_refuses_a_file_name_outside_the_dataroot_and_reads_nothing(dataroot, tmp_path, name):
    from visionpad.prep import PrepError, PrepOptions, run_prep

    name = name.format(abs=str(tmp_path / "outside.jpg"))
    sd_path = dataroot / "v1.0-mini" / "sample_data.json"
    recs = json.loads(sd_path.read_text())
    victim = next(r for r in recs if r["filename"].startswith("samples/CAM_"))
    victim["filename"] = name
    sd_path.write_text(json.dumps(recs))
    out = tmp_path / "shards"
    with pytest.raises(PrepError) as e:
        run_prep(PrepOptions(dataroot=str(dataroot), out=str(out), workers=1))
    msg = str(e.value)
    assert "\n" not in msg and victim["token"] in msg and name in msg and "leaves the dataroot" in msg
    assert not any(SECRET in p.read_bytes() for p in out.rglob("*") if p.is_file())


def test_prep_refuses_a_location_that_would_name_a_map_file_elsewhere(dataroot, tmp_path):
    from visionpad.prep import PrepError, PrepOptions, run_prep

    log_path = dataroot / "v1.0-mini" / "log.json"
    logs = json.loads(log_path.read_text())
    logs[0]["location"] = "../../../etc/passwd"
    log_path.write_text(json.dumps(logs))
    with pytest.raises(PrepError, match="log location: '../../../etc/passwd' is not a name"):
        run_prep(PrepOptions(dataroot=str(dataroot), out=str(tmp_path / "s"), workers=1))


def _npz_member(name: str, shape, dtype=np.uint8) -> tuple[str, bytes]:
    """An .npy member whose header claims ``shape`` with data of zeros (compressible to almost nothing)."""
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": np.dtype(dtype).str, "fortran_order": False, "shape": shape})
    buf.write(bytes(int(np.prod(shape)) * np.dtype(dtype).itemsize))
    return f"{name}.npy", buf.getvalue()


BOMB = """
import io, zipfile
from visionpad.occupancy.labels import OccLabelError, decode_labels
data = open({path!r}, "rb").read()
try:
    decode_labels(data, "labels.npz")
    print("read")
except OccLabelError as e:
    print("OccLabelError", e)
"""


@pytest.mark.parametrize("shape", [(16384, 16384), (200, 200, 16)])
def test_a_labels_npz_that_claims_hundreds_of_mb_is_refused_before_it_is_read(tmp_path, shape):
    from visionpad.occupancy.classes import OCC3D_DIMS

    path = tmp_path / "labels.npz"
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as z:
        for k in ("semantics", "mask_lidar", "mask_camera"):
            name, data = _npz_member(k, shape if k == "semantics" else OCC3D_DIMS)
            if shape == OCC3D_DIMS and k == "semantics":   # the right header, 256 MB of data behind it
                data = data + bytes(256 << 20)
            z.writestr(name, data)
    assert path.stat().st_size < 2 << 20
    peak, said = peak_rss_mb(BOMB.format(path=str(path)))
    clean, _ = peak_rss_mb("import visionpad.occupancy.labels")
    assert said.startswith("OccLabelError labels.npz: field 'semantics'"), said
    assert peak < clean + 64, (peak, clean)


def test_a_lock_planted_as_a_link_is_refused_and_its_target_untouched(tmp_path):
    from visionpad.train.run_folder import RunFolder, RunLocked

    victim = tmp_path / "victim.txt"
    victim.write_text("keep me")
    run = tmp_path / "run"
    run.mkdir()
    (run / ".lock").symlink_to(victim)
    with pytest.raises(RunLocked, match="symbolic link") as e:
        RunFolder(run).lock()
    assert "\n" not in str(e.value) and victim.read_text() == "keep me"


def test_a_previews_folder_planted_as_a_link_is_refused_and_nothing_is_deleted_through_it(tmp_path):
    from visionpad.train.checkpoint import ResumeError
    from visionpad.train.run_folder import RunFolder

    elsewhere = tmp_path / "photos"
    elsewhere.mkdir()
    (elsewhere / "holiday.png").write_bytes(b"png")
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    (run / "metrics.jsonl").write_text('{"step": 1}\n')
    (run / "previews").symlink_to(elsewhere)
    with pytest.raises(ResumeError, match="previews is a symbolic link"):
        RunFolder(run).prepare(resume=False, overwrite=True)
    assert (elsewhere / "holiday.png").exists()


def test_temp_files_are_created_exclusively_so_a_planted_link_at_the_old_name_is_not_followed(tmp_path):
    from visionpad.io_utils import atomic_write_bytes

    victim = tmp_path / "victim.txt"
    victim.write_text("keep me")
    target = tmp_path / "out.json"
    (tmp_path / f".out.json.tmp.{os.getpid()}").symlink_to(victim)  # the name earlier releases used
    atomic_write_bytes(target, b"new")
    assert target.read_bytes() == b"new" and victim.read_text() == "keep me"
    target.unlink()
    target.symlink_to(victim)  # a link at the destination is replaced, not written through
    atomic_write_bytes(target, b"again")
    assert not target.is_symlink() and victim.read_text() == "keep me"


def test_a_shared_extension_cache_others_can_write_is_not_loaded(tmp_path, monkeypatch):
    from visionpad.render import compiled

    cache = tmp_path / "ext"
    cache.mkdir()
    cache.chmod(0o777)   # anyone could have planted a library in it
    monkeypatch.setenv("VISIONPAD_EXT_CACHE", str(cache))
    monkeypatch.setattr(compiled, "_STATE", {})
    assert compiled.extension() is None
    why = compiled.unavailable_reason()
    assert "UnsafeCache" in why and "others can write it" in why and str(cache) in why


def test_a_metadata_cache_entry_others_could_have_planted_is_refused(shards, tmp_path, monkeypatch):
    from visionpad.datasets import AdjacentFrameDataset
    from visionpad.io_utils import UnsafeCache
    from visionpad.shards.index import read_index

    cache = tmp_path / "cache"
    monkeypatch.setenv("VISIONPAD_CACHE", str(cache))
    AdjacentFrameDataset(str(shards), shuffle=False, offsets=())   # builds the entry
    entry = cache / "meta" / f"{read_index(shards).fingerprint}-v1"
    assert entry.is_dir()
    entry.chmod(0o777)
    with pytest.raises(UnsafeCache, match="metadata cache entry .* others can write it"):
        AdjacentFrameDataset(str(shards), shuffle=False, offsets=())


def test_credentials_in_a_uri_are_never_printed_or_stored():
    from visionpad.safe_paths import redact
    from visionpad.shards import store
    from visionpad.shards.errors import ShardError

    uri = "s3://bucket/prefix?secret_key=TOPSECRET&access_key=AKIA&bogus_option=1"
    assert "TOPSECRET" not in redact(uri) and redact(uri) == "s3://bucket/prefix?<redacted>"
    assert redact("s3://user:pw@host/b") == "s3://<redacted>@host/b" and redact("/data/shards") == "/data/shards"
    with pytest.raises(ShardError) as e:
        store.filesystem(uri)
    assert "TOPSECRET" not in str(e.value) and "AKIA" not in str(e.value)


def test_output_paths_from_names_stay_in_their_folder(tmp_path):
    from visionpad.safe_paths import UnsafeName, safe_child

    assert safe_child(tmp_path, "CAM_FRONT", "abc", suffix=".png") == tmp_path / "CAM_FRONT" / "abc.png"
    for parts in (("..", "x"), ("CAM", "../x"), ("/etc", "passwd"), ("CAM", ".hidden"), ("a/b",)):
        with pytest.raises(UnsafeName):
            safe_child(tmp_path, *parts)
    (tmp_path / "link").symlink_to("/")
    with pytest.raises(UnsafeName, match="resolves outside"):
        safe_child(tmp_path, "link", "etc")


def test_no_dependency_floor_admits_a_release_with_a_known_code_execution_hole():
    import tomllib
    from pathlib import Path

    from packaging.requirements import Requirement

    deps = {Requirement(d).name: Requirement(d).specifier
            for d in tomllib.loads((Path(__file__).parents[2] / "pyproject.toml").read_text())["project"]["dependencies"]}
    for name, bad in (("torch", "2.5.1"), ("pyarrow", "14.0.0"), ("opencv-python-headless", "4.8.0.76")):
        assert bad not in deps[name], (name, bad)
    assert "2.6.0" in deps["torch"] and "14.0.1" in deps["pyarrow"] and "4.8.1.78" in deps["opencv-python-headless"]


def test_a_shard_folder_names_no_local_path(occ_shards, det_root):
    from visionpad.shards.index import read_index

    texts = [p.read_text() for p in occ_shards.iterdir() if p.suffix in (".json", ".jsonl")]
    root = str(det_root.resolve())
    assert texts and not any(root in t or str(det_root) in t for t in texts)
    src = read_index(occ_shards).source
    assert src.dataroot == "" and len(src.dataroot_id) == 16 and src.local_dataroot() == root  # found here


def test_evaluation_elsewhere_reads_the_users_own_dataroot_and_says_so_when_it_is_unknown(det_shards, det_root,
                                                                                         synth_root, tmp_path,
                                                                                         monkeypatch):
    from visionpad.train.finetune import run_finetune
    from visionpad.train.tasks.detection.task import evaluate_detection

    from ..train.test_finetune import det_cfg

    run = tmp_path / "run"
    run_finetune(det_cfg(steps=1), str(det_shards), str(run))
    ck = run / "checkpoints" / "last.pt"
    monkeypatch.setenv("VISIONPAD_CACHE", str(tmp_path / "another-machine"))  # where prep never ran
    with pytest.raises(ValueError, match="not known on this machine: pass --dataroot") as e:
        evaluate_detection(ck, str(det_shards), "val", tmp_path / "e1", pictures=0)
    assert "\n" not in str(e.value)
    with pytest.raises(ValueError, match="tables are not the ones the shards were prepared from"):
        evaluate_detection(ck, str(det_shards), "val", tmp_path / "e2", pictures=0, dataroot=str(synth_root))
    res = evaluate_detection(ck, str(det_shards), "val", tmp_path / "e3", pictures=0, dataroot=str(det_root))
    assert "official" in res and "clipped" in res


def test_the_caches_this_toolkit_writes_are_private_whatever_the_umask(shards, tmp_path, monkeypatch):
    from visionpad.datasets import AdjacentFrameDataset
    from visionpad.io_utils import check_private

    cache = tmp_path / "cache"
    monkeypatch.setenv("VISIONPAD_CACHE", str(cache))
    old = os.umask(0o002)   # a group-writable default, as on many desktops
    try:
        AdjacentFrameDataset(str(shards), shuffle=False, offsets=())
        AdjacentFrameDataset(str(shards), shuffle=False, offsets=())   # and read back
    finally:
        os.umask(old)
    for p in [cache / "meta", *(cache / "meta").iterdir()]:
        if p.is_dir():
            check_private(p, "cache")
