"""What a run shows and logs while it runs: TensorBoard and W&B beside ``metrics.jsonl``, a
progress line for a console that is not a terminal, and Ctrl-C as a request to stop after the
current block.
"""

from __future__ import annotations

import re
import signal
import threading
import time
from dataclasses import asdict
from typing import Any

from rich.console import Console


class Loggers:
    """TensorBoard and W&B beside ``metrics.jsonl``, each opened only when the run asks for it:
    every numeric column of a row is a scalar at the row's env step."""

    def __init__(self, run: Any):
        self.tb = self.wandb = None
        if run.tensorboard:
            try:
                from tensorboardX import SummaryWriter
            except ImportError:
                raise ValueError("--tensorboard needs tensorboardX: pip install 'cbfrl[tensorboard]'") from None
            self.tb = SummaryWriter(str(run.dir / "tensorboard"))
        if run.wandb:
            try:
                import wandb
            except ImportError:
                raise ValueError("--wandb needs the wandb package: pip install 'cbfrl[wandb]'") from None
            # one W&B run per run directory, resumed with it
            run_id = re.sub(r"[^\w-]", "-", run.dir.resolve().name)[:64]
            config = {"algo": run.algo, "env": run.env, "seed": run.seed, **asdict(run.config)}
            self.wandb = wandb.init(project=run.wandb, name=run.dir.name, id=run_id, resume="allow", config=config)

    def log(self, row_: dict, fps: float | None = None) -> None:
        """The row's numeric columns and, where given, the env steps per second of this session
        (``time/fps``: not in ``metrics.jsonl``, which is a function of the seed alone)."""
        scalars = {k: v for k, v in row_.items() if isinstance(v, int | float) and k not in ("block", "step")}
        if fps is not None:
            scalars["time/fps"] = fps
        if self.tb is not None:
            for name, value in scalars.items():
                self.tb.add_scalar(name, value, row_["step"])
            self.tb.flush()
        if self.wandb is not None:
            self.wandb.log(scalars, step=row_["step"])

    def close(self) -> None:
        if self.tb is not None:
            self.tb.close()
        if self.wandb is not None:
            self.wandb.finish()


def status(row_: dict, steps_per_s: float) -> str:
    """The progress bar's line after a block."""
    spi = "n/a" if row_["spi"] is None else f"{row_['spi']:.1f}"
    ret = f"{row_['eval_return']:.4g}"
    return f"step {row_['step']}  {steps_per_s:,.0f} steps/s  return {ret}  training cost {row_['cost']}  SPI {spi}"


PLAIN_EVERY = 10.0
"""Seconds between the progress lines of a run whose console is not a terminal (a log file)."""


class PlainProgress:
    """A run's progress as plain lines, for a console that is not a terminal (where a bar prints
    nothing until it ends): a line after every block, and while a block runs (one jitted call or
    a host loop, which report nothing until they return) a line every :data:`PLAIN_EVERY` seconds
    with its time so far against the last block's."""

    def __init__(self, console: Console, name: str, blocks: int, enabled: bool):
        self.console, self.name, self.blocks, self.enabled = console, name, blocks, enabled
        self.block, self.since, self.last_took = 0, time.perf_counter(), None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._beat, daemon=True)

    def __enter__(self):
        if self.enabled:
            self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join()
        return False

    def _print(self, line: str) -> None:
        self.console.print(line, soft_wrap=True, markup=False, highlight=False)

    def block_started(self, i: int) -> None:
        self.block, self.since = i, time.perf_counter()

    def block_done(self, i: int, status: str) -> None:
        self.last_took = time.perf_counter() - self.since
        if self.enabled:
            self._print(f"{self.name}: block {i + 1}/{self.blocks} done in {self.last_took:.0f} s, {status}")

    def _beat(self) -> None:
        while not self._stop.wait(PLAIN_EVERY):
            so_far = time.perf_counter() - self.since
            of = "compiling first" if self.last_took is None else f"the last took {self.last_took:.0f} s"
            self._print(f"{self.name}: block {self.block + 1}/{self.blocks} running for {so_far:.0f} s ({of})")


class Interrupted(Exception):
    """A run stopped by Ctrl-C after its current block was checkpointed."""


class StopOnInterrupt:
    """While active (in the main thread), the first Ctrl-C asks the run to stop after the current
    block; a second one interrupts at once."""

    def __init__(self):
        self.requested = False
        self._previous = None

    def _handle(self, signum, frame):
        self.requested = True
        signal.signal(signal.SIGINT, self._previous)

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGINT, self._handle)
        return self

    def __exit__(self, *exc):
        if self._previous is not None and not self.requested:
            signal.signal(signal.SIGINT, self._previous)
        return False
