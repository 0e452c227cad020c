"""The flat config: presets, overrides, one range check per key, renamed keys."""

import dataclasses

import pytest

from visionpad.config import ConfigError, make_config


def test_config_presets_and_overrides(tmp_path):
    cfg = make_config("cpu-tiny", ["lr=1e-3", "grid_dims=(8,8,2)", "use_velocity=false"], loss_preset="released-code")
    assert cfg.lr == 1e-3 and cfg.grid_dims == (8, 8, 2) and cfg.use_velocity is False
    assert (cfg.w_img, cfg.w_vel, cfg.w_pc, cfg.w_smooth) == (0.15, 0.1, 10.0, 0.001)
    assert (make_config("paper").w_img, make_config("paper").grid_dims) == (0.5, (180, 180, 5))
    with pytest.raises(ConfigError, match="unknown config key 'lrr'"):
        make_config("cpu-tiny", ["lrr=1"])
    with pytest.raises(ConfigError, match=r"'learning_rate' \(did you mean lr\?\)"):  # the initials
        make_config("cpu-tiny", ["learning_rate=1e-3"])
    with pytest.raises(ConfigError, match=r"did you mean weight_decay\?"):  # the closest spelling
        make_config("cpu-tiny", ["weightdecay=0"])
    with pytest.raises(ConfigError, match="expects int"):
        make_config("cpu-tiny", ["epochs=abc"])
    with pytest.raises(ConfigError, match="unknown preset"):
        make_config("huge")


@pytest.mark.parametrize("override, key", [
    ("tile_size=0", "tile_size"), ("batch_size=0", "batch_size"), ("feat_stride=-1", "feat_stride"),
    ("grid_max=(24,24,-2)", "grid_max"), ("grid_dims=(0,4,4)", "grid_dims"), ("mask_ratio=1", "mask_ratio"),
    ("near=0", "near"), ("far=0.05", "far"), ("warmup_steps=-1", "warmup_steps"), ("epochs=-2", "epochs"),
    ("offsets=(0,1)", "offsets"), ("lr=0", "lr"), ("render_size=(0,5)", "render_size"), ("anchor=frames", "anchor")])
def test_config_values_are_checked_once_with_the_key_named(override, key):
    from visionpad.config import PRESETS, ConfigError, make_config

    with pytest.raises(ConfigError, match=key):
        make_config("cpu-tiny", [override])
    for p in PRESETS:  # every preset itself is valid
        make_config(p)


def test_a_renamed_key_keeps_working_with_one_notice_and_errors_name_it_as_written(caplog):
    import logging

    from visionpad import config

    config._NOTICED.clear()
    with caplog.at_level(logging.WARNING, "visionpad.config"):
        cfg = make_config("cpu-tiny", ["labels=0.25", "labels_seed=3"])
        make_config("cpu-tiny", ["labels=0.5"])
    assert (cfg.subset, cfg.subset_seed) == (0.25, 3)
    notes = [r.getMessage() for r in caplog.records]
    assert len(notes) == 2 and "'labels' is deprecated: it is now 'subset'" in notes[0]
    with pytest.raises(ConfigError, match=r"'subset' \(given as 'labels'\) must be a fraction"):
        make_config("cpu-tiny", ["labels=0"])


def test_a_saved_config_of_the_earlier_keys_reads_into_the_current_ones():
    from visionpad.config import ADDED, config_from_dict

    now = make_config("cpu-tiny", ["task=detection", "init=scratch", "subset=0.25", "subset_seed=2"]).to_dict()
    # a fine-tune config as the first release wrote it: its fraction in labels, no key added since
    earlier = {k: v for k, v in now.items() if k not in ADDED}
    earlier.update(subset=1.0, subset_seed=0, labels=0.25, labels_seed=2)
    assert config_from_dict(earlier).to_dict() == {**now, **ADDED}  # added keys as the earlier runs behaved
    pre = make_config("cpu-tiny", ["subset=0.5"]).to_dict()  # a pre-training run kept its fraction in subset
    assert config_from_dict({**{k: v for k, v in pre.items() if k != "threads"}, "labels": 1.0,
                             "labels_seed": 0}).subset == 0.5
    with pytest.raises(ConfigError, match=r"missing keys \['w_pc'\]"):  # nothing else is filled in
        config_from_dict({k: v for k, v in now.items() if k != "w_pc"})
    with pytest.raises(ConfigError, match=r"unknown keys \['nope'\]"):
        config_from_dict({**now, "nope": 1})


def test_every_key_declares_its_section_and_meaning_and_the_docs_page_is_generated_from_them():
    from pathlib import Path

    from visionpad.config import Config
    from visionpad.config_doc import markdown

    for f in dataclasses.fields(Config):
        assert f.metadata["section"] and f.metadata["doc"], f.name
    page = Path(__file__).resolve().parent.parent / "docs" / "configuration.md"
    assert page.read_text() == markdown() + "\n", "regenerate: python -m visionpad.config_doc > docs/configuration.md"


def test_the_choices_declared_by_the_config_are_the_ones_the_packages_accept():
    from visionpad import config
    from visionpad.map.canvas import CANVASES, parse_canvas
    from visionpad.model import gaussian_decoder as gd
    from visionpad.render.constants import BACKENDS

    assert config.RASTER_BACKENDS == BACKENDS and config.MAP_CANVASES == tuple(CANVASES)
    assert config.MAX_PER_ANCHOR == gd.MAX_PER_ANCHOR
    declared = {f.name: f.metadata["choices"] for f in dataclasses.fields(config.Config)}
    assert declared["gs_mean"] == gd.MEANS and declared["gs_scale"] == gd.SCALES and declared["gs_rotation"] == gd.ROTATIONS
    for text in ("bevfusion", "uniad", "25:0.25", "10:0.5"):  # what the config accepts, the map package parses
        config.make_config("cpu-tiny", [f"map_canvas={text}"])
        parse_canvas(text)


def test_typed_values_are_checked_like_overrides_and_overrides_win():
    from visionpad.config import ConfigError, make_config

    cfg = make_config("cpu-tiny", ["seed=3"], values={"seed": 1, "bev_rot_deg": 10, "offsets": [-1, 2]})
    assert cfg.seed == 3 and cfg.bev_rot_deg == 10.0 and isinstance(cfg.bev_rot_deg, float) and cfg.offsets == (-1, 2)
    with pytest.raises(ConfigError, match="'seed' expects int"):
        make_config("cpu-tiny", values={"seed": "1"})
    with pytest.raises(ConfigError, match="must be"):
        make_config("cpu-tiny", values={"subset": 2.0})
    with pytest.raises(ConfigError, match="unknown config key 'sed'"):
        make_config("cpu-tiny", values={"sed": 1})
