"""The local queue that runs issue 13's `efficiency_quadruped` grid on a 2-core machine.

`selfref sweep efficiency_quadruped` runs the same runs in a pool; this queue adds what running
the grid in pieces across sessions on a small machine needs:

* **each arm's frozen code**: a run with Self-Reference (a run directory part ending in `_sr`)
  gets `--code-sr` on its PYTHONPATH, every other run `--code-plain` (docs/results.md names the
  commits), so later commits on main never mix into a half-finished grid;
* **an order of priority** over four kinds of run (`rndsr_pre`, `rndsr_ft`, `ddpg0k`,
  `ddpgsr0k`), seeds in ascending order within a kind; RND's own pretraining is never started
  (its finetunes are all in, and a finished finetune does not need its snapshot again);
* **at most one pretraining at a time**, and a finetune only once its snapshot exists and no
  unfinished run of the plan still writes it;
* **steering files** in `--control`, read before every start: `hold` (start nothing), `workers`
  (a number N: worker i starts runs only while i < N), `order` (the kinds to run, in order,
  separated by spaces). Running runs are never touched by them;
* SIGTERM forwarded to the running runs, which checkpoint and stop (docs/reliability.md); a
  failed run is retried after a minute.

Run it with the frozen plain code first on the path, so that the plan is that code's:

    PYTHONPATH=/work/effcode/src python scripts/grid_queue.py --root /work/runs/efficiency \\
        --code-plain /work/effcode/src --code-sr /work/effcode_fix/src --control /work/runs
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Collection, Mapping, Sequence
from pathlib import Path

from selfref import sweep

KINDS = ("rndsr_pre", "rndsr_ft", "ddpg0k", "ddpgsr0k")
DEFAULT_ORDER = ("ddpg0k", "rndsr_pre", "ddpgsr0k", "rndsr_ft")
RETRY_S = 60.0


def is_sr(run: sweep.Run) -> bool:
    return any(part.endswith("_sr") for part in run.run_dir.parts)


def kind(run: sweep.Run) -> str | None:
    """The run's kind, or None for the runs this queue never starts (RND's own pretraining)."""
    if run.phase == "pretrain":
        return "rndsr_pre" if is_sr(run) else None
    if run.snapshot is None:
        return "ddpgsr0k" if is_sr(run) else "ddpg0k"
    return "rndsr_ft" if is_sr(run) else None


def _seed(run: sweep.Run) -> int:
    return int(run.run_dir.name.removeprefix("seed"))


def pick(
    todo: Sequence[sweep.Run],
    producers: Mapping[str, sweep.Run],
    running: Collection[str],
    order: Sequence[str],
    failed_at: Mapping[str, float],
    now: float,
) -> sweep.Run | None:
    """The next run to start: the first kind of `order`, the lowest seed, then the directory;
    None when nothing may start now. `running` and `failed_at` are keyed by `Run.key`."""
    pretraining = any(r.key in running for r in todo if r.phase == "pretrain")

    def startable(run: sweep.Run) -> bool:
        k = kind(run)
        if k is None or k not in order or run.key in running:
            return False
        if now - failed_at.get(run.key, -RETRY_S) < RETRY_S:
            return False
        if run.phase == "pretrain" and pretraining:
            return False
        return run.snapshot is None or (
            run.snapshot.exists() and os.path.abspath(run.snapshot) not in producers
        )

    def rank(run: sweep.Run) -> tuple[int, int, str]:
        return order.index(kind(run)), _seed(run), str(run.run_dir)  # type: ignore[arg-type]

    return min(filter(startable, todo), key=rank, default=None)


def read_control(control: Path) -> tuple[bool, int, tuple[str, ...]]:
    """(hold, workers, order) from the steering files; a bad `order` or `workers` is an error."""
    hold = (control / "hold").exists()
    workers = int((control / "workers").read_text()) if (control / "workers").exists() else 2
    order = DEFAULT_ORDER
    if (control / "order").exists():
        order = tuple((control / "order").read_text().split())
        bad = [k for k in order if k not in KINDS]
        if bad:
            raise ValueError(
                f"{control / 'order'}: unknown kind {bad[0]!r}; valid: {', '.join(KINDS)}"
            )
    return hold, workers, order


class Queue:
    def __init__(self, args: argparse.Namespace) -> None:
        self.args = args
        self.lock = threading.Lock()
        self.running: dict[str, subprocess.Popen[bytes]] = {}
        self.failed_at: dict[str, float] = {}
        self.stopping = False

    def _start_next(self, worker: int) -> tuple[sweep.Run, subprocess.Popen[bytes]] | None:
        a = self.args
        hold, workers, order = read_control(a.control)
        if hold or worker >= workers:
            return None
        plan = sweep.plan("efficiency_quadruped", [f"root_dir={a.root}", "torch_threads=1"])
        run = pick(plan.todo, plan.producers(), self.running, order, self.failed_at, time.time())
        if run is None:
            return None
        env = dict(os.environ, PYTHONPATH=str(a.code_sr if is_sr(run) else a.code_plain))
        log = a.logs / ("__".join(run.run_dir.parts[-5:]) + ".log")
        log.parent.mkdir(parents=True, exist_ok=True)
        with open(log, "ab") as fh:
            proc = subprocess.Popen(run.argv(), cwd=a.cwd, env=env, stdout=fh, stderr=fh)
        self.running[run.key] = proc
        print(time.strftime("%H:%M:%S"), f"w{worker} start {run.run_dir}", flush=True)
        return run, proc

    def worker(self, worker: int) -> None:
        while not self.stopping:
            with self.lock:
                try:
                    started = None if self.stopping else self._start_next(worker)
                except ValueError as exc:  # a bad steering file: say so, keep the runs going
                    print(f"grid_queue: error: {exc}", file=sys.stderr, flush=True)
                    started = None
            if started is None:
                time.sleep(20)
                continue
            run, proc = started
            rc = proc.wait()
            with self.lock:
                self.running.pop(run.key, None)
                if rc != 0:
                    self.failed_at[run.key] = time.time()
            print(time.strftime("%H:%M:%S"), f"w{worker} end rc={rc} {run.run_dir}", flush=True)

    def stop(self, *_: object) -> None:
        with self.lock:
            self.stopping = True
            for proc in self.running.values():
                proc.send_signal(signal.SIGTERM)


def main(argv: Sequence[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--root", type=Path, required=True, help="the grid's root_dir")
    p.add_argument("--code-plain", type=Path, required=True, help="src dir for runs without SR")
    p.add_argument("--code-sr", type=Path, required=True, help="src dir for runs with SR")
    p.add_argument("--control", type=Path, required=True, help="dir of the steering files")
    p.add_argument("--logs", type=Path, help="per-run logs (default: <control>/logs)")
    p.add_argument("--cwd", type=Path, default=Path.cwd(), help="the runs' working directory")
    p.add_argument("--workers", type=int, default=2, help="worker threads (default 2)")
    args = p.parse_args(argv)
    args.logs = args.logs or args.control / "logs"
    try:
        read_control(args.control)
    except ValueError as exc:
        print(f"grid_queue: error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None
    queue = Queue(args)
    signal.signal(signal.SIGTERM, queue.stop)
    threads = [
        threading.Thread(target=queue.worker, args=(i,), daemon=True) for i in range(args.workers)
    ]
    for t in threads:
        t.start()
        time.sleep(5)
    while not queue.stopping:
        time.sleep(2)
    for proc in list(queue.running.values()):
        proc.wait()
    print(time.strftime("%H:%M:%S"), "queue stopped", flush=True)


if __name__ == "__main__":
    main()
