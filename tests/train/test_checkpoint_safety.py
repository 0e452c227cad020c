"""Loading a checkpoint runs no code: a hostile pickle with a valid header and hash is refused by every reader, and
nothing it asks for happens; checkpoints of the earlier RNG layout still load; the RNG state round-trips."""

import os
import random

import numpy as np
import pytest
import torch

from tests.train.test_finetune import TINY, _pretrain_checkpoint
from visionpad.cli.main import main
from visionpad.train.checkpoint import ResumeError, load_checkpoint, rng_state, save_checkpoint, set_rng_state


class _Hostile:
    """Unpickling this calls os.system: what a malicious checkpoint would do."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


def _hostile_checkpoint(path, marker, good):
    """The toolkit's own header and a correct sha256 of a payload that calls os.system when unpickled (written by
    hand: save_checkpoint refuses to write anything but tensors and plain data)."""
    import hashlib
    import io

    from visionpad.train.checkpoint import MAGIC

    ck = load_checkpoint(good)
    ck["config"] = {**ck["config"], "note": _Hostile(marker)}
    buf = io.BytesIO()
    torch.save(ck, buf)
    payload = buf.getvalue()
    path.write_bytes(MAGIC + hashlib.sha256(payload).hexdigest().encode() + b"\n" + payload)


def test_a_hostile_checkpoint_runs_nothing_in_any_reader(det_shards, shards, tmp_path, capsys):
    good, bad, marker = tmp_path / "good.pt", tmp_path / "hostile.pt", tmp_path / "PWNED"
    _pretrain_checkpoint(good)
    _hostile_checkpoint(bad, marker, good)
    with pytest.raises(ResumeError, match=r"hostile.pt: refused: its pickle needs code .*(posix|os)\.system"):
        load_checkpoint(bad)
    for argv in (["finetune", "--shards", str(det_shards), "--out", str(tmp_path / "ft"), "--init", str(bad),
                  "--max-steps", "1", *TINY],
                 ["evaluate", "--checkpoint", str(bad), "--shards", str(shards)],
                 ["render", "--checkpoint", str(bad), "--shards", str(shards), "--out", str(tmp_path / "r")]):
        rc = main(argv)
        err = capsys.readouterr().err.strip().splitlines()
        assert rc == 2 and err[-1].startswith("error: ") and "refused" in err[-1], (argv, err[-3:])
        assert "Traceback" not in "\n".join(err)
    assert not marker.exists()
    # the payload really calls os.system when unpickled without the restriction (the test is not vacuous)
    import io

    payload = bad.read_bytes().partition(b"\n")[2]
    torch.load(io.BytesIO(payload), weights_only=False)
    assert marker.exists()


def test_checkpoints_of_the_first_release_layout_still_load(tmp_path):
    """The first release stored numpy's RNG tuple (a uint32 array) and numpy str scalars (the loader's scene tokens):
    written here with torch.save directly, as that release did."""
    import hashlib
    import io

    from visionpad.train.checkpoint import MAGIC

    state = {"rng": {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate(),
                     "cuda": None}, "data": {"scenes": [np.str_("scene-0001")]}, "step": 3}
    buf = io.BytesIO()
    torch.save(state, buf)
    payload = buf.getvalue()
    (tmp_path / "old.pt").write_bytes(MAGIC + hashlib.sha256(payload).hexdigest().encode() + b"\n" + payload)
    ck = load_checkpoint(tmp_path / "old.pt")
    assert ck["step"] == 3 and isinstance(ck["rng"]["numpy"][1], np.ndarray) and ck["data"]["scenes"] == ["scene-0001"]
    set_rng_state(ck["rng"])
    with pytest.raises(TypeError, match=r"state\['rng'\]\['numpy'\]\[1\] is a numpy.ndarray"):
        save_checkpoint(tmp_path / "new.pt", state)  # what this release writes holds plain data only


def test_the_rng_state_round_trips_through_a_checkpoint(tmp_path):
    np.random.seed(5)
    torch.manual_seed(5)
    random.seed(5)
    np.random.normal()  # a cached gaussian is part of numpy's state
    save_checkpoint(tmp_path / "r.pt", {"rng": rng_state()})
    want = (np.random.normal(3), torch.rand(3), random.random())
    np.random.seed(0)
    torch.manual_seed(0)
    random.seed(0)
    set_rng_state(load_checkpoint(tmp_path / "r.pt")["rng"])
    got = (np.random.normal(3), torch.rand(3), random.random())
    assert np.array_equal(got[0], want[0]) and torch.equal(got[1], want[1]) and got[2] == want[2]
