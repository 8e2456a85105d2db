"""Files that would exhaust memory or block the solve CLI are refused in one line, exit 2, small peak memory.

Each CLI runs in a subprocess that records its own peak resident memory, so that a refusal that came
after reading what the file declares shows up as a peak of gigabytes.
"""

from __future__ import annotations

import os
import struct
import subprocess
import sys
import zipfile
import zlib

import pytest

from gpi_jax.problem.obstacles import OccupancyGrid

pytestmark = pytest.mark.slow  # subprocess command lines

SMALL = ["--nx", "5", "--nth", "6", "--nv", "3", "--nw", "3", "--no-progress", "--no-compile-cache"]
# VmHWM is this process image's own peak (ru_maxrss would count the forking parent's pages too).
_PEAK = ("import atexit, sys\n"
         "out = sys.argv.pop(1)\n"
         "hwm = lambda: next(l.split()[1] for l in open('/proc/self/status') if l.startswith('VmHWM'))\n"
         "atexit.register(lambda: open(out, 'w').write(hwm()))\n"
         "from gpi_jax.cli.solve import main\n"
         "sys.exit(main(sys.argv[1:]))")


def _refused(tmp_path, *args) -> tuple[str, float]:
    """``(stderr, peak GiB)`` of a solve CLI that must exit 2 with one line (within 120 s)."""
    peak = tmp_path / "peak.txt"
    run = subprocess.run([sys.executable, "-c", _PEAK, str(peak), *SMALL, *args], capture_output=True, text=True,
                         cwd=tmp_path, timeout=120)
    assert run.returncode == 2, run.stderr[-2000:]
    assert run.stderr.count("\n") == 1 and "Traceback" not in run.stderr, run.stderr[-2000:]
    return run.stderr, int(peak.read_text()) / 2**20  # VmHWM is in KiB


def _png(path, width: int, height: int) -> None:
    """A PNG that declares ``width x height`` grey pixels, with a tiny IDAT (its header is what counts)."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 64))
                     + chunk(b"IEND", b""))


@pytest.mark.parametrize("side", [30000, 5000])
def test_a_map_png_declaring_too_many_pixels_is_refused_from_its_header(tmp_path, side):
    _png(tmp_path / "map.png", side, side)
    err, peak = _refused(tmp_path, "--map", "map.png", "--map-extent", "-3,3,-3,3")
    assert f"declares {side} x {side} pixels" in err
    assert peak < 0.5
    with pytest.raises(ValueError, match="more than the 16777216 a map may have"):
        OccupancyGrid.from_png(tmp_path / "map.png", (-3, 3, -3, 3))


def test_a_track_that_is_a_fifo_is_refused_without_opening_it(tmp_path):
    os.mkfifo(tmp_path / "track.csv")
    err, peak = _refused(tmp_path, "--track", "track.csv")
    assert "is not a regular file" in err and peak < 0.5


def test_a_checkpoint_member_of_a_gigabyte_is_refused_before_it_is_read(tmp_path):
    ckpt = tmp_path / "c.npz"
    done = subprocess.run([sys.executable, "-m", "gpi_jax.solve", *SMALL, "--checkpoint", str(ckpt), "--max-iter", "1",
                           "--out", str(tmp_path / "t.h5")], capture_output=True, text=True, cwd=tmp_path, timeout=300)
    assert ckpt.is_file(), done.stderr[-2000:]
    bomb = tmp_path / "bomb.npz"
    with zipfile.ZipFile(ckpt) as src, zipfile.ZipFile(bomb, "w", zipfile.ZIP_DEFLATED) as dst:
        for info in src.infolist():
            dst.writestr(info.filename, src.read(info))
        with dst.open("extra.npy", "w", force_zip64=True) as fh:  # 1 GiB of zeros in a few MiB
            for _ in range(64):
                fh.write(bytes(2**24))
    assert bomb.stat().st_size < 16 * 2**20
    err, peak = _refused(tmp_path, "--checkpoint", str(bomb), "--resume", "--out", str(tmp_path / "t2.h5"))
    assert "unknown arrays ['extra']" in err and peak < 0.5
