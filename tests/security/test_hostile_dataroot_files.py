"""The files inside someone else's dataroot (``visionpad.safe_files``): a symbolic link that leads out of the root is
refused (a LiDAR sweep or camera image linked to any file of this machine would be copied into the shards), a link
that stays inside is followed, a FIFO is refused instead of hanging prep, a file larger than its kind allows is
refused before it is read, and ``--follow-links`` is the user's word that links out are theirs."""

import os
import shutil
import subprocess
import sys

import pytest

from visionpad.prep import PrepError, PrepOptions, run_prep

from .hostile import peak_rss_mb

SECRET = b"the machine's private key, 40 bytes long"  # a multiple of 20 bytes: it would pass as LiDAR points


@pytest.fixture
def dataroot(synth_root, tmp_path):
    root = tmp_path / "root"
    shutil.copytree(synth_root, root)
    (tmp_path / "secret.bin").write_bytes(SECRET * 3)
    return root


def _lidar_file(root):
    return sorted((root / "samples" / "LIDAR_TOP").glob("*.pcd.bin"))[0]


def _camera_file(root):
    return sorted((root / "samples" / "CAM_FRONT").glob("*.jpg"))[0]


def _no_secret(out):
    return not any(SECRET in p.read_bytes() for p in out.rglob("*") if p.is_file())


@pytest.mark.parametrize("which", ["lidar", "camera"])
def test_a_link_out_of_the_dataroot_is_refused_and_nothing_of_its_target_is_written(dataroot, tmp_path, which):
    victim = _lidar_file(dataroot) if which == "lidar" else _camera_file(dataroot)
    target = tmp_path / "secret.bin"
    if which == "camera":  # a real JPEG elsewhere on the machine
        target = tmp_path / "elsewhere.jpg"
        target.write_bytes(_camera_file(dataroot).read_bytes() + SECRET)
    victim.unlink()
    victim.symlink_to(target)
    out = tmp_path / "shards"
    with pytest.raises(PrepError) as e:
        run_prep(PrepOptions(dataroot=str(dataroot), out=str(out), workers=1))
    msg = str(e.value)
    assert "\n" not in msg and victim.name in msg and "outside the root" in msg and "--follow-links" in msg
    assert not out.exists() or _no_secret(out)
    # the user's word: links out are theirs
    run_prep(PrepOptions(dataroot=str(dataroot), out=str(tmp_path / "vouched"), workers=1, follow_links=True))


def test_a_folder_linked_out_of_the_dataroot_is_refused(dataroot, tmp_path):
    moved = tmp_path / "other-disk" / "LIDAR_TOP"
    shutil.move(str(dataroot / "samples" / "LIDAR_TOP"), moved)
    (dataroot / "samples" / "LIDAR_TOP").symlink_to(moved)
    with pytest.raises(PrepError, match="its folder is a link to .*outside the root"):
        run_prep(PrepOptions(dataroot=str(dataroot), out=str(tmp_path / "s"), workers=1))
    run_prep(PrepOptions(dataroot=str(dataroot), out=str(tmp_path / "vouched"), workers=1, follow_links=True))


def test_a_link_inside_the_dataroot_is_followed(dataroot, tmp_path):
    a, b = sorted((dataroot / "samples" / "CAM_FRONT").glob("*.jpg"))[:2]
    b.unlink()
    b.symlink_to(os.path.relpath(a, b.parent))  # one image stored once, named twice
    s = run_prep(PrepOptions(dataroot=str(dataroot), out=str(tmp_path / "s"), workers=1))
    assert s["images"] > 0 and not s["rejected"]


def test_a_fifo_is_refused_not_waited_on(dataroot, tmp_path):
    victim = _lidar_file(dataroot)
    victim.unlink()
    os.mkfifo(victim)
    out = subprocess.run([sys.executable, "-m", "visionpad", "prep", "--dataroot", str(dataroot), "--out",
                          str(tmp_path / "s")], capture_output=True, text=True, timeout=120)
    err = out.stderr.strip().splitlines()
    assert out.returncode == 2 and err[-1].startswith("error: ") and "not a regular file" in err[-1], out.stderr[-500:]


def test_a_huge_sparse_image_is_refused_before_it_is_read(dataroot, tmp_path):
    victim = _camera_file(dataroot)
    head = victim.read_bytes()
    with open(victim, "r+b") as f:
        f.truncate(768 << 20)  # 768 MB on paper, a few KB on disk: a valid JPEG header, then zeros
    code = f"""
        from visionpad.prep import PrepError, PrepOptions, run_prep
        try:
            run_prep(PrepOptions(dataroot={str(dataroot)!r}, out={str(tmp_path / 's')!r}, workers=1))
        except PrepError as e:
            print("PrepError", e)
    """
    peak, said = peak_rss_mb(code)
    assert said.startswith("PrepError") and "more than a camera image may hold" in said, said
    with open(victim, "r+b") as f:  # the clean dataroot, for the reference peak
        f.truncate(len(head))
    clean, said = peak_rss_mb(code.replace("'s'", "'clean'").replace(str(tmp_path / "s"), str(tmp_path / "clean")))
    assert peak < clean + 128, (peak, clean)
