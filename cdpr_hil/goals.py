"""Goal trajectories x_goal(t) for the controllers (paper sec. 4.1, 4.2, eq. 18) and from CSV files.

``preview`` says what the controller may know: the aerial-videography controller sees only the goal's
current value, held over its horizon (the paper's camera following an unpredictable subject); the
dynamic-workspace controller sees the whole goal, x_goal(t + k h) at every stage k.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


class GoalFileError(ValueError):
    """A goal file that cannot be used; the message names the file and line."""


@dataclass(frozen=True)
class Goal:
    """Base class: subclasses implement :meth:`positions` for an array of times (s) → (k, 3) metres."""

    preview: bool = False

    @property
    def name(self) -> str:
        return type(self).__name__

    def positions(self, times_s: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def position(self, t_s: float) -> np.ndarray:
        return self.positions(np.array([t_s]))[0]


@dataclass(frozen=True)
class FigureEight(Goal):
    """Sec. 4.1: [a cos(ωt), a sin(ωt) cos(ωt), z], a = 0.5 m, ω = 2 rad/s, z = −0.25 m."""

    amplitude_m: float = 0.5
    omega_radps: float = 2.0
    z_m: float = -0.25
    t0_s: float = 0.0

    @property
    def name(self) -> str:
        return "figure8"

    def positions(self, times_s: np.ndarray) -> np.ndarray:
        s = self.omega_radps * (np.asarray(times_s, dtype=float) + self.t0_s)
        a = self.amplitude_m
        return np.column_stack([a * np.cos(s), a * np.sin(s) * np.cos(s), np.full_like(s, self.z_m)])


@dataclass(frozen=True)
class Circle(Goal):
    """Sec. 4.2: [R cos(ωt), R sin(ωt)], R = 2 m, ω = 10 rad/s, outside the static workspace.

    The paper leaves z free (α₃ = 0: the height follows from the pendulum frequency); ``z_m`` is only
    what is reported and drawn for it.
    """

    radius_m: float = 2.0
    omega_radps: float = 10.0
    z_m: float = -0.5
    t0_s: float = 0.0
    preview: bool = True

    @property
    def name(self) -> str:
        return "circle"

    def positions(self, times_s: np.ndarray) -> np.ndarray:
        s = self.omega_radps * (np.asarray(times_s, dtype=float) + self.t0_s)
        return np.column_stack(
            [self.radius_m * np.cos(s), self.radius_m * np.sin(s), np.full_like(s, self.z_m)]
        )


_PAPER_POINTS_M = ((2.0, 0.0, -0.5), (-2.0, 2.0, -0.25), (0.0, -2.0, -0.5), (0.0, 0.0, -0.75))
_PAPER_TIMES_S = (1.0, 2.0, 3.0, 4.0)


@dataclass(frozen=True)
class PointToPoint(Goal):
    """Eq. 18: x⁰ + Σ_d (x^d − x⁰) exp(−ε (t − T^d)²); the paper's points, times and ε = 10 by default."""

    start_m: tuple[float, float, float] = (0.0, 0.0, -0.5)
    points_m: tuple[tuple[float, float, float], ...] = _PAPER_POINTS_M
    times_s: tuple[float, ...] = _PAPER_TIMES_S
    epsilon_per_s2: float = 10.0
    preview: bool = True

    def __post_init__(self) -> None:
        if len(self.points_m) != len(self.times_s):
            raise ValueError(f"{len(self.points_m)} points but {len(self.times_s)} times")

    @property
    def name(self) -> str:
        return "point-to-point"

    def positions(self, times_s: np.ndarray) -> np.ndarray:
        t = np.asarray(times_s, dtype=float)[:, None]
        x0 = np.asarray(self.start_m)
        pts = np.asarray(self.points_m) - x0  # (d, 3)
        weights = np.exp(-self.epsilon_per_s2 * (t - np.asarray(self.times_s)[None, :]) ** 2)  # (k, d)
        return x0 + weights @ pts


@dataclass(frozen=True)
class CsvGoal(Goal):
    """Piecewise-linear goal through the rows ``t, x, y, z`` of a CSV file; held before and after."""

    path: str = ""
    t_s: np.ndarray = field(default_factory=lambda: np.zeros(1))
    xyz_m: np.ndarray = field(default_factory=lambda: np.zeros((1, 3)))

    @property
    def name(self) -> str:
        return Path(self.path).name

    @classmethod
    def load(cls, path: str | Path, preview: bool = True) -> CsvGoal:
        t, xyz = read_goal_csv(path)
        return cls(preview=preview, path=str(path), t_s=t, xyz_m=xyz)

    def positions(self, times_s: np.ndarray) -> np.ndarray:
        t = np.asarray(times_s, dtype=float)
        return np.column_stack([np.interp(t, self.t_s, self.xyz_m[:, i]) for i in range(3)])


def read_goal_csv(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Rows of ``t, x, y, z`` (s, m); an optional header line; strictly increasing, finite times."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise GoalFileError(f"{path}: cannot read goal file: {exc.strerror}") from None
    rows: list[tuple[float, ...]] = []
    for lineno, row in enumerate(csv.reader(text.splitlines()), start=1):
        if not row or all(not c.strip() for c in row) or row[0].lstrip().startswith("#"):
            continue
        if lineno == 1 and not _is_number(row[0]):
            if [c.strip().lower() for c in row] != ["t", "x", "y", "z"]:
                raise GoalFileError(f"{path}:{lineno}: header must be 't, x, y, z', got {row}")
            continue
        if len(row) != 4:
            raise GoalFileError(f"{path}:{lineno}: expected 4 columns t, x, y, z, got {len(row)}")
        try:
            values = tuple(float(c) for c in row)
        except ValueError:
            raise GoalFileError(f"{path}:{lineno}: not a number in {row}") from None
        if not all(math.isfinite(v) for v in values):
            raise GoalFileError(f"{path}:{lineno}: NaN or infinite value in {row}")
        if rows and values[0] <= rows[-1][0]:
            raise GoalFileError(
                f"{path}:{lineno}: time {values[0]} s does not increase (previous {rows[-1][0]} s)"
            )
        rows.append(values)
    if not rows:
        raise GoalFileError(f"{path}: no data rows")
    data = np.asarray(rows)
    return data[:, 0], data[:, 1:]


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


SCENARIOS: dict[str, type[Goal]] = {"figure8": FigureEight, "circle": Circle, "point-to-point": PointToPoint}


def goal_from_name(name: str, start_m: Sequence[float] | None = None, preview: bool | None = None) -> Goal:
    """A scenario by name (``figure8``, ``circle``, ``point-to-point``) or a ``.csv`` path."""
    if name.lower().endswith(".csv"):
        return CsvGoal.load(name, preview=True if preview is None else preview)
    cls = SCENARIOS.get(name)
    if cls is None:
        raise ValueError(f"unknown scenario {name!r}: use one of {', '.join(SCENARIOS)} or a .csv file")
    kwargs: dict = {}
    if preview is not None:
        kwargs["preview"] = preview
    if cls is PointToPoint and start_m is not None:
        kwargs["start_m"] = tuple(float(v) for v in start_m)
    return cls(**kwargs)
