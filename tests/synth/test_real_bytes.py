"""``synth --placeholder-images real``: the same tables as a tiny placeholder world, every camera file its own JPEG of
nuScenes' size at 1600x900 (distinct bytes, a decodable image of the table's size, the file's own token in its
comment), LiDAR the shared placeholder; prep stores those bytes unchanged."""

from __future__ import annotations

import hashlib
import json

import cv2
import numpy as np
import pyarrow as pa

from visionpad.cli.main import main
from visionpad.shards.index import read_index
from visionpad.synth.real_bytes import QUALITY, pattern, with_comment


def comment_of(data: bytes) -> bytes:
    assert data[:4] == b"\xff\xd8\xff\xfe"
    n = int.from_bytes(data[4:6], "big")
    return data[6:6 + n - 2]


def test_a_comment_segment_keeps_the_image():
    img = pattern(3, 64, 36)
    jpg = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, QUALITY])[1].tobytes()
    tagged = with_comment(jpg, b"token-1")
    assert comment_of(tagged) == b"token-1" and len(tagged) == len(jpg) + 4 + 7
    np.testing.assert_array_equal(cv2.imdecode(np.frombuffer(tagged, np.uint8), 1),
                                  cv2.imdecode(np.frombuffer(jpg, np.uint8), 1))


def test_real_bytes_placeholder_world(tmp_path):
    common = ["--version", "v1.0-trainval", "--scenes", "2", "--seconds", "1.0", "--seed", "5", "--width", "1600",
              "--height", "900"]
    assert main(["synth", "--out", str(tmp_path / "real"), "--placeholder-images", "real", *common]) == 0
    assert main(["synth", "--out", str(tmp_path / "tiny"), "--placeholder-images", *common]) == 0
    tables = sorted(p.name for p in (tmp_path / "real" / "v1.0-trainval").glob("*.json"))
    for name in tables:   # the same world: only the files' bytes differ
        assert (tmp_path / "real" / "v1.0-trainval" / name).read_bytes() == \
            (tmp_path / "tiny" / "v1.0-trainval" / name).read_bytes(), name
    sd = json.loads((tmp_path / "real" / "v1.0-trainval" / "sample_data.json").read_text())
    cams = [r for r in sd if r["fileformat"] == "jpg"]
    sizes, hashes = [], set()
    for r in cams[::7]:
        data = (tmp_path / "real" / r["filename"]).read_bytes()
        assert comment_of(data) == r["token"].encode()
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        assert img.shape == (r["height"], r["width"], 3) == (900, 1600, 3)
        sizes.append(len(data))
        hashes.add(hashlib.sha256(data).hexdigest())
    assert len(hashes) == len(sizes) > 10                          # every file its own bytes
    assert 120_000 < min(sizes) and max(sizes) < 180_000         # nuScenes' 100-250 KB per image, ~150 KB
    lidar = [r for r in sd if r["fileformat"] == "pcd"]
    assert lidar and len({(tmp_path / "real" / r["filename"]).stat().st_ino for r in lidar}) == 1
    assert main(["prep", "--dataroot", str(tmp_path / "real"), "--version", "v1.0-trainval", "--out",
                 str(tmp_path / "shards")]) == 0
    idx = read_index(tmp_path / "shards")
    by_token = {r["token"]: r for r in cams}
    stored = 0
    for sh in idx.shards:
        t = pa.ipc.open_file(str(tmp_path / "shards" / sh.files["cams"].file)).read_all()
        for tok, jpeg in zip(t.column("token").to_pylist(), t.column("jpeg").to_pylist()):
            assert jpeg == (tmp_path / "real" / by_token[tok]["filename"]).read_bytes()
            stored += 1
    assert stored == len(cams)
