"""Several dataroots into one shard folder: ``--dataroot`` repeatable (``PATH:VERSION``) and a collection folder whose
datasets are found by layout; each dataroot recorded in index.json as a source, its shards byte for byte those of
preparing it alone; a scene that two dataroots share refused; a re-run resumes every shard; splits resolve over
every source; what reads one dataroot's tables refuses scenes of several."""

import json
import shutil

import pytest

from visionpad.cli.main import main as cli_main
from visionpad.prep import PrepError, PrepOptions, run_prep
from visionpad.prep.run import find_datasets
from visionpad.shards.errors import ShardError, SplitError
from visionpad.shards.index import read_index
from visionpad.shards.splits import index_split, resolve_train_split
from visionpad.synth import SynthOptions, generate

SMALL = dict(scenes=2, seconds=1.5, width=64, height=36, seed=3, supersample=1, drop_prob=0.0, occ3d=False,
             occ_min=(-8.0, -8.0, -2.0), occ_max=(8.0, 8.0, 4.0), occ_voxel=2.0)


@pytest.fixture(scope="module")
def collection(tmp_path_factory):
    """A folder of two datasets: a v1.0-mini world and a v1.0-trainval world of other scenes."""
    root = tmp_path_factory.mktemp("collection")
    generate(SynthOptions(out=str(root / "a"), version="v1.0-mini", **SMALL))
    generate(SynthOptions(out=str(root / "b"), version="v1.0-trainval", scene_offset=20, **SMALL))
    return root


@pytest.fixture(scope="module")
def both(collection, tmp_path_factory):
    out = tmp_path_factory.mktemp("both") / "shards"
    s = run_prep(PrepOptions(dataroot=str(collection / "a"), dataroots=(f"{collection / 'b'}:v1.0-trainval",),
                             out=str(out), shard_size_mb=0.001))
    return out, s


def _names(idx, source=None):
    return {n for sh in idx.shards if source is None or sh.source == source for n in sh.scene_names}


def test_two_dataroots_become_one_shard_folder_with_both_sources(collection, both, tmp_path):
    out, summary = both
    idx = read_index(out)
    assert [s.version for s in idx.sources] == ["v1.0-mini", "v1.0-trainval"] and idx.source == idx.sources[0]
    assert len({s.dataroot_id for s in idx.sources}) == 2
    assert summary["scenes"] == idx.num_scenes == 4 and {sh.source for sh in idx.shards} == {0, 1}
    # each dataroot's shards are the ones preparing it alone writes, byte for byte; one dataroot's index as before
    for k, sub in enumerate(("a", "b")):
        alone = tmp_path / sub
        run_prep(PrepOptions(dataroot=str(collection / sub), version=idx.sources[k].version, out=str(alone),
                             shard_size_mb=0.001))
        one = read_index(alone)
        assert not one.sources and "sources" not in json.loads((alone / "index.json").read_text())
        assert "source" not in json.loads((alone / "index.json").read_text())["shards"][0]
        mine = [sh for sh in idx.shards if sh.source == k]
        assert [sorted((t, f.sha256) for t, f in sh.files.items()) for sh in mine] == \
            [sorted((t, f.sha256) for t, f in sh.files.items()) for sh in one.shards]
        assert _names(idx, k) == _names(one)
    # a re-run resumes every shard
    again = run_prep(PrepOptions(dataroot=str(collection / "a"), dataroots=(f"{collection / 'b'}:v1.0-trainval",),
                                 out=str(out), shard_size_mb=0.001))
    assert again["reused_shards"] == len(idx.shards)
    assert json.loads((out / "index.json").read_text()) == idx.to_json()


def test_splits_resolve_over_every_source(both):
    out, _ = both
    idx = read_index(out)
    a, b = _names(idx, 0), _names(idx, 1)
    assert index_split(idx, None) is None and index_split(idx, "all") is None
    from nuscenes.utils.splits import create_splits_scenes

    devkit = create_splits_scenes(verbose=False)
    assert index_split(idx, "train") & (a | b) == set(devkit["train"]) & (a | b)
    with pytest.raises(SplitError, match="no common train split"):   # mini_train vs train: the run names one
        resolve_train_split("", str(out))
    assert resolve_train_split("all", str(out)) is None
    from visionpad.datasets import AdjacentFrameDataset

    ds = AdjacentFrameDataset(str(out), offsets=(), split="all")
    assert set(ds.scene_names) == a | b
    with pytest.raises(ShardError, match="come from 2 of the shards' dataroots"):
        idx.source_of(ds.scene_names, "detection evaluation")
    assert idx.source_of(sorted(b), "detection evaluation").version == "v1.0-trainval"


def test_a_scene_two_dataroots_share_is_refused(collection, tmp_path):
    copy = tmp_path / "copy"
    shutil.copytree(collection / "a", copy)
    with pytest.raises(PrepError, match=r"scene name '.*' is in both .* \(v1.0-mini\) and .*copy \(v1.0-mini\)"):
        run_prep(PrepOptions(dataroot=str(collection / "a"), dataroots=(str(copy),), out=str(tmp_path / "o")))
    with pytest.raises(PrepError, match="given twice"):
        run_prep(PrepOptions(dataroot=str(collection / "a"), dataroots=(str(collection / "a"),),
                             out=str(tmp_path / "o")))
    with pytest.raises(PrepError, match="--occ-root with several dataroots"):
        run_prep(PrepOptions(dataroot=str(collection / "a"), dataroots=(f"{collection / 'b'}:v1.0-trainval",),
                             out=str(tmp_path / "o"), occ_root=str(tmp_path)))
    assert not (tmp_path / "o" / "index.json").exists()


def test_a_collection_is_found_by_layout(collection, both, tmp_path):
    assert find_datasets(collection) == [(collection / "a", "v1.0-mini"), (collection / "b", "v1.0-trainval")]
    # TIER IV's T4: <dataset_id>/<version>/annotation/scene.json, one dataroot per recorded scene
    t4 = tmp_path / "t4"
    for ds in ("ds-2", "ds-1"):
        (t4 / ds / "0" / "annotation").mkdir(parents=True)
        (t4 / ds / "0" / "annotation" / "scene.json").write_text("[]")
    (t4 / "notes").mkdir()
    assert find_datasets(t4) == [(t4 / "ds-1" / "0", "annotation"), (t4 / "ds-2" / "0", "annotation")]
    with pytest.raises(PrepError, match="no dataset found"):
        find_datasets(t4 / "notes")
    # the command line: --collection, and --dataroot given twice
    out = tmp_path / "c"
    assert cli_main(["prep", "--collection", str(collection), "--out", str(out), "--shard-size-mb", "0.001"]) == 0
    assert read_index(out).to_json()["shards"] == read_index(both[0]).to_json()["shards"]
    out2 = tmp_path / "d"
    assert cli_main(["prep", "--dataroot", str(collection / "a"), "--dataroot", f"{collection / 'b'}:v1.0-trainval",
                     "--out", str(out2), "--shard-size-mb", "0.001"]) == 0
    assert read_index(out2).to_json()["shards"] == read_index(both[0]).to_json()["shards"]
