from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cdpr_hil.goals import Circle, CsvGoal, FigureEight, GoalFileError, PointToPoint, goal_from_name


def test_figure_eight_of_sec_4_1() -> None:
    g = FigureEight()
    t = np.array([0.0, 0.3])
    expected = np.array([[0.5, 0.0, -0.25], [0.5 * np.cos(0.6), 0.5 * np.sin(0.6) * np.cos(0.6), -0.25]])
    np.testing.assert_allclose(g.positions(t), expected)
    assert not g.preview


def test_circle_of_sec_4_2_is_previewed() -> None:
    g = Circle()
    assert g.preview
    np.testing.assert_allclose(g.position(np.pi / 20)[:2], [0.0, 2.0], atol=1e-12)


def test_point_to_point_eq_18() -> None:
    g = PointToPoint()
    assert g.preview
    np.testing.assert_allclose(g.position(-10.0), [0, 0, -0.5], atol=1e-12)
    # At T^d the goal is the point itself up to the tails of its neighbours, exp(-ε·1²) = e^-10.
    np.testing.assert_allclose(g.position(2.0), [-2.0, 2.0, -0.25], atol=3 * 2.0 * np.exp(-10))


def test_csv_goal_interpolates(tmp_path: Path) -> None:
    path = tmp_path / "g.csv"
    path.write_text("t, x, y, z\n0, 0, 0, -0.5\n1, 0.2, 0, -0.5\n# comment\n2, 0.2, 0.4, -0.3\n")
    g = goal_from_name(str(path))
    assert isinstance(g, CsvGoal) and g.preview
    np.testing.assert_allclose(g.position(0.5), [0.1, 0, -0.5])
    np.testing.assert_allclose(g.position(1.5), [0.2, 0.2, -0.4])
    np.testing.assert_allclose(g.position(9.0), [0.2, 0.4, -0.3])


@pytest.mark.parametrize(
    ("text", "line", "reason"),
    [
        ("0,0,0,-0.5\n1,0,0\n", 2, "expected 4 columns"),
        ("0,0,0,-0.5\n1,0,zero,-0.5\n", 2, "not a number"),
        ("0,0,0,-0.5\n1,0,nan,-0.5\n", 2, "NaN"),
        ("0,0,0,-0.5\n2,0,0,-0.5\n1,0,0,-0.5\n", 3, "does not increase"),
        ("time,x,y,z\n0,0,0,-0.5\n", 1, "header"),
    ],
)
def test_bad_goal_rows_are_refused_with_line_number(
    tmp_path: Path, text: str, line: int, reason: str
) -> None:
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(GoalFileError, match=f":{line}: .*{reason}"):
        CsvGoal.load(path)


def test_unknown_scenario() -> None:
    with pytest.raises(ValueError, match="unknown scenario"):
        goal_from_name("spiral")
