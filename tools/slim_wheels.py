"""Rewrite the wheelhouse's MuJoCo wheels without the parts frx never imports.

    python tools/slim_wheels.py wheelhouse

Why: a device call carries at most 64 MiB, and it must carry the wheelhouse beside the run
directory's seed (`.device/seed`, the state a fresh machine resumes from). At paper scale the
seed is ~49 MB (four base policies of ~11.8 MB each; NOTES.md, session 31), and the wheelhouse
was 38.6 MB, 26.7 of it the mujoco wheel: its `experimental/` studio viewer alone is 15.8 MB
compressed, the Filament renderer 1.9 MB, and mujoco-mjx ships 6.5 MB of test models. None of
them is imported by `import mujoco` or `from mujoco import mjx`; frx renders with its own ray
caster. RECORD is rewritten to list only what is kept (pip reads it to uninstall). Idempotent.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import zipfile
from pathlib import Path

# Path prefixes dropped, per distribution (the wheel file name's first field).
DROP = {
    "mujoco": ("mujoco/experimental/", "mujoco/_render_filament", "mujoco/rendering/filament/",
               "mujoco/testdata/"),
    "mujoco_mjx": ("mujoco/mjx/test_data/",),
}


def slim(wheel: Path) -> tuple[int, int]:
    """Rewrite `wheel` in place without DROP's paths; returns (bytes before, bytes after)."""
    drop = DROP.get(wheel.name.split("-")[0], ())
    before = wheel.stat().st_size
    with zipfile.ZipFile(wheel) as zin:
        names = zin.namelist()
        gone = {n for n in names if n.startswith(drop)}
        if not gone:
            return before, before
        fd, tmp = tempfile.mkstemp(suffix=".whl", dir=wheel.parent)
        os.close(fd)
        with zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as zout:
            for info in zin.infolist():
                if info.filename in gone:
                    continue
                data = zin.read(info.filename)
                if info.filename.endswith(".dist-info/RECORD"):
                    rows = data.decode().splitlines()
                    data = ("\n".join(r for r in rows if r.split(",")[0] not in gone) + "\n").encode()
                zout.writestr(info, data, compress_type=zipfile.ZIP_DEFLATED)
    os.chmod(tmp, 0o644)  # mkstemp makes it 0600
    os.replace(tmp, wheel)
    return before, wheel.stat().st_size


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("wheelhouse", type=Path)
    a = ap.parse_args()
    for w in sorted(a.wheelhouse.glob("*.whl")):
        b, s = slim(w)
        if b != s:
            print(f"{w.name}: {b / 1e6:.1f} -> {s / 1e6:.1f} MB")
    total = sum(f.stat().st_size for f in a.wheelhouse.iterdir() if f.is_file())
    print(f"wheelhouse: {total / 1e6:.1f} MB")


if __name__ == "__main__":
    main()
