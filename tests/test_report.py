"""The end-of-run structure report: its R^2 table (``mist_torchrl.evaluation.report.r2_table``) and matrix plot."""

import math

from mist_torchrl.evaluation.report import r2_table


def test_a_factor_constant_on_the_held_out_steps_prints_as_const_and_is_explained():
    full = {"hand_x": 0.997, "obj0_z": math.nan}
    masked = {"hand_x": 0.990, "obj0_z": math.nan}
    table = r2_table(full, masked, None, {"hand_x"}, None, 5, 32)
    rows = {line.split()[0]: line.split()[1:] for line in table.splitlines()[2:]}
    assert rows["hand_x"] == ["0.997", "0.990", "-", "yes"]
    assert rows["obj0_z"] == ["const", "const", "-", "no"]
    assert "nan" not in table
    assert "const: the factor did not change on the held-out steps" in table
    assert "open gates 5/32" in table


def test_a_table_without_constant_factors_has_no_const_line():
    table = r2_table({"lamp": 0.9, "noise": -0.02}, None, {"lamp"}, None, 0.8, 4, 32)
    assert "const" not in table
    assert "   -0.020       -  no       -" in table
    assert "mask F1 0.80, open gates 4/32" in table


def test_the_r2_matrix_marks_a_constant_factor_const_instead_of_nan(tmp_path, monkeypatch):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from mist_torchrl.evaluation.report import plot_r2_matrix

    figures = []
    monkeypatch.setattr(plt.Figure, "savefig", lambda self, *a, **k: figures.append(self))
    rows = {"full latent": {"lamp": 0.95, "goal_y": math.nan}, "closed coordinates": {"lamp": -0.3, "goal_y": 0.0}}
    plot_r2_matrix(tmp_path / "r2.png", rows, ("lamp",))
    (ax,) = [a for a in figures[0].axes if a.get_title()]
    assert sorted(t.get_text() for t in ax.texts) == ["0.00", "0.00", "0.95", "const"]


def test_a_table_from_few_probe_episodes_says_so_and_one_from_enough_does_not():
    full = {"goal_x": -10.07, "lamp": 0.39}
    few = r2_table(full, None, None, None, None, None, None, episodes=8)  # the debug preset's probe episodes
    assert "held out: 60% of 8 episodes" in few
    assert "the probe had 3 episodes to fit on: R^2 far below 0 means it could not fit" in few
    enough = r2_table(full, None, None, None, None, None, None, episodes=64)  # the default
    assert "held out: 60% of 64 episodes" in enough and "could not fit" not in enough
