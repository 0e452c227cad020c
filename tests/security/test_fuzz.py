"""Property-based hostile inputs (Hypothesis, fixed seed and budget): every surface a stranger's file reaches is
mutated many ways and read by the command that reads it; every case ends in success or in one of the toolkit's own
one-line errors (the ones the CLI prints as ``error: ...``), never a traceback of another kind, a hang, or memory
far above a clean read. ``VISIONPAD_FUZZ_EXAMPLES`` raises the budget (benchmarks/fuzz.py)."""

from __future__ import annotations

import io
import json
import os
import resource
import shutil

import numpy as np
import pytest
from hypothesis import HealthCheck, Verbosity, given, settings
from hypothesis import strategies as st

from .fuzz_surfaces import JSON, mutated_bytes, mutated_json, npz_bytes, time_limit, write
from .hostile import republish, table_path

EXAMPLES = int(os.environ.get("VISIONPAD_FUZZ_EXAMPLES", "20"))
FUZZ = settings(max_examples=EXAMPLES, deadline=None, derandomize=True, database=None, print_blob=False,
                verbosity=Verbosity.quiet, suppress_health_check=list(HealthCheck))
# a surface's cases may raise this process's peak memory by at most this much (the clean reads included)
PEAK_GROWTH_MB = 512
TRIED: dict = {}  # surface -> cases run (benchmarks/fuzz.py prints it)


def _peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def ends_well(fn, surface: str) -> None:
    """Run one case: success or one of the toolkit's one-line errors; anything else fails the test."""
    from visionpad.cli.main import one_line_error

    TRIED[surface] = TRIED.get(surface, 0) + 1
    try:
        with time_limit():
            fn()
    except Exception as e:  # noqa: BLE001 - the property: which exceptions a hostile file may end in
        line = one_line_error(e)
        import traceback

        where = "".join(traceback.format_exception(e, limit=-4))[-1500:]
        assert line is not None, f"{surface}: {type(e).__name__}: {str(e)[:300]}\n{where}"
        assert "\n" not in line.strip() or surface == "prep tables", f"{surface}: not one line: {line!r}"


@pytest.fixture
def peak():
    start = _peak_mb()
    yield
    assert _peak_mb() - start < PEAK_GROWTH_MB, (_peak_mb(), start)


@pytest.fixture(scope="module")
def clean_index(shards):
    return json.loads((shards / "index.json").read_text())


def test_index_json(shards, clean_index, tmp_path_factory, peak, monkeypatch):
    from visionpad.datasets import AdjacentFrameDataset
    from visionpad.shards.index import read_index

    folder = tmp_path_factory.mktemp("fuzz-index") / "shards"
    shutil.copytree(shards, folder)

    @FUZZ
    @given(mutated_json(clean_index))
    def case(idx):
        write(folder / "index.json", idx)

        def read():
            read_index(folder)
            AdjacentFrameDataset(str(folder), shuffle=False, offsets=(), verify="size")
        ends_well(read, "index.json")
    case()


def test_shard_tables(shards, tmp_path_factory, peak, monkeypatch):
    from visionpad.datasets import AdjacentFrameDataset, StreamingLoader
    from visionpad.shards import verify as v

    monkeypatch.setenv("VISIONPAD_CACHE", str(tmp_path_factory.mktemp("fuzz-cache")))
    base = tmp_path_factory.mktemp("fuzz-tables")
    clean = {k: table_path(shards, 0, k).read_bytes() for k in ("cams", "keyframes")}
    n = [0]

    @FUZZ
    @given(st.sampled_from(["cams", "keyframes"]), st.data())
    def case(kind, data):
        n[0] += 1
        folder = base / f"s{n[0]}"  # a fresh copy: a mapped table is never rewritten under its reader
        shutil.copytree(shards, folder)
        bad = data.draw(mutated_bytes(clean[kind]))
        republish(folder, 0, kind, bad)
        v._VERIFIED.clear()

        def read():
            ds = AdjacentFrameDataset(str(folder), shuffle=False, offsets=(), on_bad_image="raise")
            next(iter(StreamingLoader(ds)))
        ends_well(read, "shard tables")
        shutil.rmtree(folder, ignore_errors=True)
    case()


def test_image_headers(shards, peak):
    import cv2

    from visionpad.jpeg_header import jpeg_size
    from tests.security.hostile import read_table

    jpeg = read_table(shards).column("jpeg")[0].as_py()

    @FUZZ
    @given(mutated_bytes(jpeg, head=700))
    def case(data):
        def read():
            try:
                w, h = jpeg_size(data)
            except ValueError:
                return  # refused before decoding: the dataset skips the image with one warning
            if w * h <= 8192 * 8192:
                cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        ends_well(read, "image headers")
    case()


def test_labels_npz(peak):
    from visionpad.occupancy.classes import OCC3D_DIMS
    from visionpad.occupancy.labels import decode_labels

    clean = npz_bytes({"semantics": np.zeros(OCC3D_DIMS, np.uint8), "mask_lidar": np.ones(OCC3D_DIMS, np.uint8),
                       "mask_camera": np.ones(OCC3D_DIMS, np.uint8)})

    @FUZZ
    @given(st.one_of(mutated_bytes(clean), mutated_bytes(clean, head=200)))
    def case(data):
        ends_well(lambda: decode_labels(data, "labels.npz"), "labels.npz")
    case()


def test_checkpoints_and_backbones(tmp_path_factory, peak):
    import torch

    from visionpad.config import make_config
    from visionpad.model.backbone_weights import read_state_dict
    from visionpad.train.checkpoint import load_checkpoint, save_checkpoint
    from visionpad.train.encoder_init import load_trained

    d = tmp_path_factory.mktemp("fuzz-ck")
    cfg = make_config("cpu-tiny").to_dict()
    save_checkpoint(d / "clean.pt", {"model": {"w": torch.zeros(4)}, "config": cfg, "step": 1})
    clean = (d / "clean.pt").read_bytes()
    buf = io.BytesIO()
    torch.save({"stem.0.weight": torch.zeros(8, 3, 4, 4)}, buf)
    backbone = buf.getvalue()

    @FUZZ
    @given(st.sampled_from(["bytes", "config", "backbone"]), st.data())
    def case(kind, data):
        p = d / "case.pt"
        if kind == "bytes":
            write(p, data.draw(mutated_bytes(clean)))
            ends_well(lambda: load_checkpoint(p), "checkpoints")
        elif kind == "config":
            save_checkpoint(p, {"model": {"w": torch.zeros(4)}, "config": data.draw(mutated_json(cfg)), "step": 1})
            ends_well(lambda: load_trained(p, "pretrain"), "checkpoint configs")
        else:
            write(p, data.draw(mutated_bytes(backbone)))
            ends_well(lambda: read_state_dict(p), "backbone files")
    case()


def test_splits_and_class_maps(tmp_path_factory, peak):
    from visionpad.detection.class_map import read_class_map
    from visionpad.shards.splits import read_splits_file

    d = tmp_path_factory.mktemp("fuzz-json")

    @FUZZ
    @given(JSON, st.binary(max_size=64))
    def case(obj, raw):
        write(d / "splits.json", obj)
        ends_well(lambda: read_splits_file(d / "splits.json"), "splits.json")
        write(d / "classes.json", obj)
        ends_well(lambda: read_class_map(d / "classes.json"), "class maps")
        write(d / "raw.json", raw)
        ends_well(lambda: read_splits_file(d / "raw.json"), "splits.json")
        ends_well(lambda: read_class_map(d / "raw.json"), "class maps")
    case()


def test_prep_tables(synth_root, tmp_path_factory, peak):
    from visionpad.prep import PrepOptions, run_prep

    base = tmp_path_factory.mktemp("fuzz-prep")
    root = base / "root"
    shutil.copytree(synth_root, root)
    tables = {t: json.loads((root / "v1.0-mini" / f"{t}.json").read_text())
              for t in ("sample_data", "sample", "scene", "log", "sensor", "calibrated_sensor", "ego_pose")}
    n = [0]

    @settings(FUZZ, max_examples=max(4, EXAMPLES // 3))
    @given(st.sampled_from(sorted(tables)), st.data())
    def case(table, data):
        n[0] += 1
        rows = tables[table]
        i = data.draw(st.integers(0, len(rows) - 1))
        bad = [*rows[:i], data.draw(mutated_json(rows[i])), *rows[i + 1:]]
        write(root / "v1.0-mini" / f"{table}.json", bad)
        try:
            ends_well(lambda: run_prep(PrepOptions(dataroot=str(root), out=str(base / f"out{n[0]}"), workers=1)),
                      "prep tables")
        finally:
            write(root / "v1.0-mini" / f"{table}.json", rows)
            shutil.rmtree(base / f"out{n[0]}", ignore_errors=True)
    case()
