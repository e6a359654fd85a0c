"""tune: the simulator's step response shows the paper's P-only overshoot and the PD gains settling."""

import json

import pytest
import typer
from typer.testing import CliRunner

from uavq_cli.cli.analysis import register
from uavq_cli.config import ControllerConfig, SimConfig
from uavq_cli.analysis.tune import compare, step_response

runner = CliRunner()


def app() -> typer.Typer:
    a = typer.Typer()
    register(a)
    return a


def test_p_only_overshoots_more_than_pd_and_pd_settles():
    before, after = compare(ControllerConfig())  # the paper's Kp 0.8, Ki 0, Kd 0.9
    assert before.kd == 0 and before.ki == 0 and before.kp == after.kp == 0.8
    assert before.overshoot_m > 0.1 > 0.02 > after.overshoot_m
    assert after.settle_s is not None and after.steady_state_error_m < 0.01
    assert after.steady_state_error_m < before.steady_state_error_m
    assert after.arrive_s is not None and after.arrive_s >= after.enter_s + ControllerConfig().dwell_s - 1e-3


def test_step_response_numbers_by_hand():
    # with no lag to speak of and a pure P, the error decays without overshoot: e(t) ≈ exp(-Kp t)
    r = step_response(ControllerConfig(kp=0.5, kd=0.0, max_speed_mps=20), SimConfig(tau_s=0.001), duration_s=8)
    assert r.overshoot_m == 0.0
    assert r.enter_s == pytest.approx(-__import__("math").log(0.3) / 0.5, abs=0.1)
    assert r.error_m[0] == pytest.approx(1.0)
    assert r.settle_s == r.enter_s


def test_big_gain_leaves_the_radius_again():
    r = step_response(ControllerConfig(kp=6.0, kd=0.0, max_speed_mps=20), SimConfig(tau_s=1.5), duration_s=5)
    assert r.overshoot_m > 0.5
    assert r.settle_s > r.enter_s + 1.0  # entered, overshot out of d, came back later
    short = step_response(ControllerConfig(kp=6.0, kd=0.0, max_speed_mps=20), SimConfig(tau_s=1.5), duration_s=1.5)
    assert short.settle_s is None  # outside d when the window ends


def test_cli_json_and_png(tmp_path):
    out = tmp_path / "t.png"
    r = runner.invoke(app(), ["tune", "--kp", "0.8", "--kd", "0.9", "--out", str(out), "--json"])
    assert r.exit_code == 0, r.output
    d = json.loads(r.output)
    assert d["p_only"]["overshoot_m"] > d["given"]["overshoot_m"]
    assert d["png"] == str(out)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_cli_table(tmp_path):
    r = runner.invoke(app(), ["tune", "--no-png"])
    assert r.exit_code == 0, r.output
    assert "overshoot" in r.output and "P only (Kp=0.8)" in r.output


@pytest.mark.parametrize("args", [["--kp", "-1"], ["--kd", "-0.1"], ["--ki", "-2"], ["--radius", "0"],
                                  ["--tau", "0"], ["--cell-size", "-1"], ["--duration", "0"],
                                  ["--duration", "1e9"]])
def test_bad_input_is_one_line_exit_2(args, tmp_path):
    r = runner.invoke(app(), ["tune", "--out", str(tmp_path / "x.png"), *args])
    assert r.exit_code == 2, r.output
    assert len(r.output.strip().splitlines()) == 1 and "error" in r.output


def test_out_is_a_folder(tmp_path):
    r = runner.invoke(app(), ["tune", "--out", str(tmp_path)])
    assert r.exit_code == 2 and "is a folder" in r.output
