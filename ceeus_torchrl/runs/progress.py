"""What a long free-play run shows while it runs: a bar over env steps, an ETA, a log line per iteration.

The ETA models the two parts of an iteration separately. Collection
(planning and simulation) costs about the same per env step all run long;
training runs a fixed number of epochs over ALL data so far, so its
gradient steps grow with every iteration and a constant-rate ETA would
underestimate a long run several times over. :class:`EtaModel` therefore
times seconds per env step and seconds per gradient step and sums the
gradient steps every remaining iteration will take.
"""

from __future__ import annotations

import collections
import datetime
import logging
import math
from collections.abc import Callable, Mapping

from tqdm import tqdm

log = logging.getLogger("cee_us")


class EtaModel:
    """Remaining time of a free-play run: collection per env step, training per gradient step.

    The rates are recent ones: collection over the last ``window`` rounds of
    episodes, training from the latest training phase, so the one-off compile
    time of the first planning call and of the first training phase (20-60 s)
    fades instead of inflating the ETA of a long run for its first iterations.

    Args:
        steps_per_iteration: env steps each iteration collects.
        iterations: the run's iterations.
        steps_per_fit: gradient steps one training phase takes on a buffer of
            N transitions (``EnsembleTrainer.steps_per_fit``).
        window: rounds of episodes the collection rate is measured over.

    Examples:
        >>> eta = EtaModel(100, 4, steps_per_fit=lambda n: n // 10)
        >>> eta.add_collection(100, 10.0)        # 0.1 s per env step
        >>> eta.remaining(100, trained=0) is None   # training not timed yet
        True
        >>> eta.add_training(10, 5.0)            # 0.5 s per gradient step
        >>> eta.remaining(100, trained=1)        # 300 steps + 20 + 30 + 40 gradient steps
        75.0
    """

    def __init__(self, steps_per_iteration: int, iterations: int,
                 steps_per_fit: Callable[[int], int], window: int = 10) -> None:
        self.steps_per_iteration = int(steps_per_iteration)
        self.iterations = int(iterations)
        self.steps_per_fit = steps_per_fit
        self._rounds: collections.deque[tuple[int, float]] = collections.deque(maxlen=window)
        self._training: tuple[int, float] | None = None  # the latest phase's steps, seconds

    def add_collection(self, steps: int, seconds: float) -> None:
        """Record a round of ``steps`` env steps collected in ``seconds``."""
        self._rounds.append((int(steps), float(seconds)))

    def add_training(self, gradient_steps: int, seconds: float) -> None:
        """Record one training phase of ``gradient_steps`` steps that took ``seconds``."""
        if gradient_steps > 0:
            self._training = (int(gradient_steps), float(seconds))

    def collection_remaining(self, steps_done: int) -> float | None:
        """Seconds to collect the run's remaining env steps; ``None`` before any was timed."""
        steps = sum(s for s, _ in self._rounds)
        if steps == 0:
            return None
        seconds = sum(t for _, t in self._rounds)
        return (self.iterations * self.steps_per_iteration - steps_done) * seconds / steps

    def remaining(self, steps_done: int, trained: int) -> float | None:
        """Seconds left after ``steps_done`` env steps and ``trained`` training phases.

        ``None`` until both a collection and a training phase were timed.
        """
        collect = self.collection_remaining(steps_done)
        if collect is None or self._training is None:
            return None
        steps, seconds = self._training
        future = sum(self.steps_per_fit((i + 1) * self.steps_per_iteration)
                     for i in range(trained, self.iterations))
        return collect + future * seconds / steps


def format_seconds(seconds: float | None) -> str:
    """``1:02:03``, ``3 d 4:05:06`` or ``?``.

    Examples:
        >>> format_seconds(3723.4), format_seconds(3 * 86400 + 5), format_seconds(None)
        ('1:02:03', '3 d 0:00:05', '?')
    """
    if seconds is None or not math.isfinite(seconds):
        return "?"
    days, rest = divmod(int(round(seconds)), 86400)
    clock = str(datetime.timedelta(seconds=rest))
    return f"{days} d {clock}" if days else clock


ITERATION_LINE = (
    ("interaction/rel_one_object_time", "one object"),
    ("interaction/rel_wall_time", "walls"),
    ("interaction/rel_air_time", "in air"),
    ("interaction/rel_obj_flip_time", "flips"),
    ("train/loss", "train loss"),
    ("heldout/loss", "held-out loss"),
    ("heldout/error_objects", "held-out object MSE"),
    ("rnd/loss", "RND loss"),
    ("time/planning", "planning s"),
    ("time/simulation", "simulation s"),
    ("time/training", "training s"),
    ("buffer_size", "buffer"),
)
"""The metrics of the per-iteration log line, in order, with their labels."""


def iteration_line(iteration: int, iterations: int, metrics: Mapping[str, float],
                   eta: float | None) -> str:
    """One log line for a finished iteration (1-based in the text).

    Examples:
        >>> iteration_line(0, 250, {"train/loss": 0.01234, "time/training": 1234.5,
        ...                         "buffer_size": 2000}, 3600.0)
        'iteration 1/250: train loss 0.0123, training s 1234, buffer 2000, ETA 1:00:00'
    """
    parts = [f"{label} {_number(metrics[key])}" for key, label in ITERATION_LINE if key in metrics]
    parts.append(f"ETA {format_seconds(eta)}")
    return f"iteration {iteration + 1}/{iterations}: " + ", ".join(parts)


def _number(value: float) -> str:
    """Three significant digits, but large numbers (seconds, buffer sizes) in full."""
    return f"{value:.0f}" if abs(value) >= 1000 else f"{value:.3g}"


class RunProgress:
    """A tqdm bar over the run's env steps with :class:`EtaModel`'s ETA in its postfix.

    Args:
        eta: the run's ETA model.
        desc: the bar's label.
        steps_done: env steps already collected (a resumed run).
        trained: training phases already done.
    """

    BAR = "{desc}: {percentage:3.0f}%|{bar}| {n_fmt}/{total_fmt} steps [{elapsed}{postfix}]"

    def __init__(self, eta: EtaModel, desc: str, steps_done: int, trained: int) -> None:
        self.eta = eta
        self.steps_done = int(steps_done)
        self.trained = int(trained)
        total = eta.iterations * eta.steps_per_iteration
        self.bar = tqdm(total=total, initial=self.steps_done, desc=desc, unit="step",
                        bar_format=self.BAR, dynamic_ncols=True)
        self._phase = "done" if self.trained == eta.iterations else "collecting"
        self._refresh()

    def _refresh(self) -> None:
        remaining = self.eta.remaining(self.steps_done, self.trained)
        if remaining is None:  # before the first training phase: a lower bound
            part = self.eta.collection_remaining(self.steps_done)
            text = "ETA ?" if part is None else f"ETA > {format_seconds(part)} (training not timed yet)"
        else:
            text = f"ETA {format_seconds(remaining)}"
        iteration = min(self.trained + 1, self.eta.iterations)
        self.bar.set_postfix_str(f"{text}, iteration {iteration}/{self.eta.iterations} "
                                 f"{self._phase}", refresh=True)

    def step(self, steps: int) -> None:
        """``steps`` env steps were taken (called by the env during collection)."""
        self.bar.update(int(steps))

    def collected(self, steps_done: int, steps: int, seconds: float) -> None:
        """A batch of ``steps`` env steps finished in ``seconds``; ``steps_done`` in all now."""
        self.eta.add_collection(steps, seconds)
        self.steps_done = int(steps_done)
        self.bar.n = self.steps_done
        self._refresh()

    def training(self) -> None:
        """The training phase of the current iteration starts."""
        self._phase = "training"
        self._refresh()

    def trained_iteration(self, gradient_steps: int, seconds: float) -> None:
        """The training phase finished: ``gradient_steps`` steps in ``seconds``."""
        self.eta.add_training(gradient_steps, seconds)
        self.trained += 1
        self._phase = "done" if self.trained == self.eta.iterations else "collecting"
        self._refresh()

    def remaining(self) -> float | None:
        """The ETA in seconds, ``None`` until collection and training were timed."""
        return self.eta.remaining(self.steps_done, self.trained)

    def close(self) -> None:
        self.bar.close()
