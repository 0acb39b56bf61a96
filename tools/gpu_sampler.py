"""What the card and the host do while a device call's steps run: every few seconds one line of
the GPU's utilisation and memory, the load average, and each `frx` process's share of a CPU
since the line before (from /proc: `ps` gives a lifetime average), plus, where NVIDIA's MPS is on,
how many client processes its server has.

Why: a PPO iteration of the main lane took 2.6-2.8 s on an H200 alone and 5.5-6.6 s whenever
anything ran beside it (session 44: a terminal collection, compiles in the host lane, the
earlier phases' training), and the logs cannot say whether the card was full or the process
driving it short of CPU. tools/gpu_session.sh starts this in the background for the whole call.

    python3 tools/gpu_sampler.py OUT.tsv [--every 5]
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import time
from pathlib import Path

TICK = os.sysconf("SC_CLK_TCK")


def frx_processes() -> dict[int, tuple[str, int]]:
    """pid -> (the frx command, user + system CPU ticks so far) of every `frx.cli` process."""
    out = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            args = (d / "cmdline").read_bytes().split(b"\0")
            stat = (d / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        words = [a.decode(errors="replace") for a in args if a]
        # The interpreter itself (not a `timeout` or shell wrapped around it): `python -m frx.cli`.
        if "frx.cli" not in words or not Path(words[0]).name.startswith("python"):
            continue
        cmd = " ".join(words[words.index("frx.cli") + 1:])
        out[int(d.name)] = (cmd, int(stat[11]) + int(stat[12]))  # utime, stime (fields 14-15)
    return out


def gpu() -> str:
    if not shutil.which("nvidia-smi"):
        return "-"
    try:
        r = subprocess.run(["nvidia-smi", "--query-gpu=utilization.gpu,memory.used",
                            "--format=csv,noheader,nounits"], capture_output=True, text=True, timeout=10)
        return r.stdout.strip().splitlines()[0].replace(" ", "") if r.stdout.strip() else "-"
    except (OSError, subprocess.TimeoutExpired):
        return "-"


def mps_clients() -> str:
    """The MPS servers' client counts ("-" without MPS)."""
    if not os.environ.get("CUDA_MPS_PIPE_DIRECTORY") or not shutil.which("nvidia-cuda-mps-control"):
        return "-"

    def ask(q: str) -> list[str]:
        r = subprocess.run(["nvidia-cuda-mps-control"], input=q + "\n", capture_output=True,
                           text=True, timeout=10)
        return r.stdout.split()

    try:
        return ",".join(str(len(ask(f"get_client_list {s}"))) for s in ask("get_server_list")) or "0"
    except (OSError, subprocess.TimeoutExpired):
        return "?"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--every", type=float, default=5.0)
    a = ap.parse_args()
    before, t_before = frx_processes(), time.time()
    with open(a.out, "a") as f:
        f.write("time\tgpu_util_%,mem_MiB\tload1\tmps_clients\tcpu_%:command;...\n")
        while True:
            time.sleep(a.every)
            now, t = frx_processes(), time.time()
            span = (t - t_before) * TICK
            share = [f"{100 * (ticks - before.get(pid, ('', ticks))[1]) / span:.0f}:{cmd[:70]}"
                     for pid, (cmd, ticks) in sorted(now.items())]
            f.write(f"{t:.0f}\t{gpu()}\t{os.getloadavg()[0]:.1f}\t{mps_clients()}\t{'; '.join(share)}\n")
            f.flush()
            before, t_before = now, t


if __name__ == "__main__":
    main()
