"""Run child processes (`ddp_job` under ``torchrun``, the CLI) with a timeout, leaving no process behind."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import torch

JOB = Path(__file__).with_name("ddp_job.py")
REPO = Path(__file__).resolve().parents[2]


def child_env() -> dict[str, str]:
    """This environment for a child: no inherited torchrun rank variables, one thread, the repo importable."""
    env = {k: v for k, v in os.environ.items() if k not in ("RANK", "WORLD_SIZE", "LOCAL_RANK")}
    env.update(OMP_NUM_THREADS="1", PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]))
    return env


def run_to_end(cmd: list[str], *, timeout_s: float, what: str | None = None) -> str:
    """Run ``cmd`` in its own process group from the repo root; return its output (stdout and stderr).

    Raises `AssertionError` with the output's tail when it fails or outlives ``timeout_s`` (its whole
    process group is then killed).
    """
    what = what or " ".join(cmd)
    proc = subprocess.Popen(cmd, env=child_env(), cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            start_new_session=True)
    try:
        log, _ = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        log, _ = proc.communicate()
        raise AssertionError(f"{what} did not finish in {timeout_s} s:\n{log.decode()[-4000:]}") from None
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    if proc.returncode != 0:
        raise AssertionError(f"{what} failed ({proc.returncode}):\n{log.decode()[-4000:]}")
    return log.decode()


def torchrun_job(kind: str, tmp: Path, out: Path, *, nproc: int = 2, timeout_s: float = 120.0) -> list[dict]:
    """Launch ``ddp_job.py kind`` on ``nproc`` local ranks (gloo) with torchrun; ``nproc=0``: one plain
    process without torchrun. Return each rank's result."""
    result = tmp / f"{kind}_{nproc}_result"
    launcher = ([] if nproc == 0 else
                ["-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={nproc}"])
    run_to_end([sys.executable, *launcher, str(JOB), kind, str(tmp), str(out), str(result)],
               timeout_s=timeout_s, what=f"torchrun {kind}")
    return [torch.load(f"{result}.rank{r}.pt", weights_only=False) for r in range(max(nproc, 1))]
