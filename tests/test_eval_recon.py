"""`planted eval recon --quick`: the Table-3-like evaluation end to end (seconds)."""
import re

import numpy as np
import pytest

from planted.offline import eval_recon as E
from tests.conftest import need


def _need_data():
    from planted.offline import mocap
    need(mocap.MOCAP_ROOT)


def test_quick_cli_prints_every_method(capsys):
    _need_data()
    from planted.cli.main import main
    assert main(["eval", "recon", "--quick", "--splits", "test"]) == 0
    out = capsys.readouterr().out
    metrics = out.split("per-joint")[0].splitlines()             # the first table
    rows = {m: line for line in metrics for m in E.METHODS if line.startswith(f"| {m} |")}
    assert set(rows) == set(E.METHODS)
    skate = {m: float(re.split(r"\s*\|\s*", rows[m])[2]) for m in rows}
    assert skate["two-stage-gt"] < skate["stage1"] < skate["raw"]
    assert skate["two-stage"] < 0.6 * skate["stage1"]          # the contact model's locks work
    assert "per-joint PA-MPJPE" in out and sum(line.startswith("| raw |") for line in out.splitlines()) == 2


def test_joint_table_pairs_left_and_right():
    e = np.full(25, 0.040)
    from planted.stream.layout import INDEX
    e[INDEX["RKnee"]] = 0.080
    table = {"raw": {"pa_joint": np.full(25, 0.050)}, "two-stage": {"pa_joint": e}}
    out = E.format_joint_table(table, "t").splitlines()
    head = [c.strip() for c in out[1].split("|")]
    row = [c.strip() for c in out[-1].split("|")]
    assert row[head.index("Knee")] == "40 / 80" and row[head.index("Hip")] == "40 / 40"
    assert float(row[-2]) > 1.05                               # R/L shows the lopsided knee


def test_metrics_on_a_perfect_prediction_are_zero():
    _need_data()
    from planted.offline import synth
    clip = sorted(synth.split_lists(True)["test"], key=lambda c: c.key)[0]
    obs = E.make_obs(clip, 0, 40)
    world = obs.gt_world.copy()
    m = E.take_metrics(obs, world, obs.gt_cam)
    for k in ("mpjpe", "pa_mpjpe", "world_mpjpe", "accel", "float", "pen"):
        assert m[k][0] / max(m[k][1], 1) < 1e-6, k
    # GT feet themselves barely move while labelled in contact (the labels' speed threshold)
    assert m["skate"][0] / max(m["skate"][1], 1) < 0.01


def test_noisy_3d_has_the_documented_error_sizes():
    rng = np.random.default_rng(0)
    gt = np.zeros((200, 25, 3)) + [0.0, 0.0, 4.0]
    gt[:, :, 1] += np.linspace(-0.8, 0.8, 25)
    obs = E.noisy_3d(gt, np.ones((200, 25), bool), rng)
    rel = (obs - obs[:, 8:9]) - (gt - gt[:, 8:9])
    assert 0.01 < np.abs(rel).mean() < 0.15               # a few cm
    assert (obs[:, :, 2] > 0).all()


def test_param_flags_become_recon_options_and_a_typo_is_rejected():
    from planted.offline.eval_recon import _recon_params
    from planted.stream.errors import ConfigError
    assert _recon_params(["sigma_tie_m=0", "stage2=false", "foot_lock=never"]) == {
        "sigma_tie_m": 0, "stage2": False, "foot_lock": "never"}
    with pytest.raises(ConfigError, match="sigma_tye"):
        _recon_params(["sigma_tye=0"])
