"""The command line end to end, and a short closed-loop run through it (small settings)."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from helpers import finite_or_null, strict
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxnmpc import cli


@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    """`jaxnmpc simulate` in process, as a user runs it (~50 s under load: its float32 closed
    loop and the figures, which the tests below read)."""
    out = tmp_path_factory.mktemp("sim")
    code = cli.main(["simulate", "--scenario", "rectangle", "--duration", "6", "--no-animation",
                     "--out", str(out)])
    assert code == 0
    return out


def test_simulate_writes_figures_and_metrics(short_run):
    for name in ("rectangle_metrics.json", "rectangle_scene.png", "rectangle_tracking.png",
                 "rectangle_clearance.png", "rectangle_joints.png", "rectangle_nn_obstacle.png"):
        assert (short_run / name).stat().st_size > 0, name


def test_short_closed_loop_holds_bounds_and_converges(short_run):
    m = strict((short_run / "rectangle_metrics.json").read_text())
    finite_or_null(m)
    # 6 s: shorter than the transient and than k = 40, so those figures are null (not NaN)
    assert m["rms_tracking_error_m"] is None and m["max_nn_horizon_error_after_k40_m"] is None
    assert m["fallback_steps"] == 0
    assert max(m["max_voltage_V"]) <= 24.0 + 1e-4
    assert np.all(np.array(m["max_joint_speed_rad_s"]) <= np.array(m["joint_speed_bound_rad_s"]))
    assert m["min_clearance_m"] > 0
    # started 27 cm off the path: the tracking error shrinks from the displaced start
    assert m["duration_s"] == pytest.approx(6.0)
    assert m["initial_tracking_error_m"] > 0.2
    assert m["final_tracking_error_m"] < 0.02


def test_bad_flag_is_one_line_and_status_2():
    r = subprocess.run([sys.executable, "-m", "jaxnmpc.cli", "simulate", "--Q", "-1"],
                       capture_output=True, text=True)
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0 and "--Q" in r.stderr
    assert "Traceback" not in r.stderr


def test_unwritable_out_is_reported_before_computing(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("")
    r = subprocess.run([sys.executable, "-m", "jaxnmpc.cli", "paper", "--out",
                        str(blocker / "sub")], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "--out" in r.stderr and "compiling" not in r.stdout


def test_each_command_s_default_out_is_made_when_it_is_missing(tmp_path, monkeypatch):
    """A new user's `jaxnmpc paper` (no --out) writes into ./paper_out: the default directory is
    checked and made as a given one is, for every command."""
    monkeypatch.chdir(tmp_path)
    parser = cli.build_parser()
    for command in ("paper", "simulate", "monte-carlo", "tune", "oracle"):
        out = parser.parse_args([command]).out
        assert out.is_dir() and out.parent == Path("."), command


def test_nc_above_np_rejected():
    assert cli.main(["simulate", "--Np", "2", "--Nc", "3"]) == 2


def test_margin_settings_without_a_margin_rejected(capsys):
    """--reach-steps and --obstacle-speed set the margin, which is off by default: given
    without it they would change nothing, so the command refuses them, naming both."""
    assert cli.main(["monte-carlo", "--reach-steps", "0", "--obstacle-speed", "0.1"]) == 2
    err = capsys.readouterr().err
    assert "--reach-steps" in err and "--obstacle-speed" in err and err.count("\n") == 1
    parse = cli.build_parser().parse_args
    assert parse(["monte-carlo", "--margin", "max", "--reach-steps", "0"]).reach_steps == 0
    with pytest.raises(SystemExit):
        parse(["monte-carlo", "--margin", "max", "--obstacle-speed", "-0.1"])
    # the library's entry point says the same, and applies them where the margin is on
    from jaxnmpc import nmpc, studies

    assert cli.MARGIN_SETTINGS == studies.MARGIN_SETTINGS
    with pytest.raises(ValueError, match="reach_steps"):
        studies.margin_config(nmpc.NMPCConfig.paper(), "off", reach_steps=1.0)
    on = studies.margin_config(nmpc.NMPCConfig.paper(), "conformal", obstacle_speed=0.3)
    assert (float(on.obstacle_speed), float(on.reach_steps)) == (0.3, 2.0)


def test_plant_flag():
    assert cli.build_parser().parse_args(["simulate"]).plant == "builtin"
    assert cli.build_parser().parse_args(["simulate", "--plant", "mujoco"]).plant == "mujoco"
    r = subprocess.run([sys.executable, "-m", "jaxnmpc.cli", "simulate", "--plant", "gazebo"],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "--plant" in r.stderr and "Traceback" not in r.stderr


def test_the_differentiating_commands_default_to_the_derivative_of_what_ran():
    """sensitivity: float64, implicit derivatives of solves run to their KKT point (its own
    budget unless asked); tune: float64 and unrolled derivatives of the preset's real-time
    solves (docs/sensitivity.md: the implicit rule is 10x off where solves stop short);
    --check off. sensitivity's one gradient in forward mode (one call: less to compile and to
    hold), tune's by sensitivity.value_and_grad's choice (forward: one number)."""
    parse = cli.build_parser().parse_args
    defaults = {"sensitivity": ("implicit", None, "forward"), "tune": ("unrolled", None, "auto")}
    for command, (differentiation, iterations, mode) in defaults.items():
        args = parse([command])
        assert (args.precision, args.differentiation) == ("float64", differentiation)
        assert args.iterations == iterations
        assert parse([command, "--iterations", "7"]).iterations == 7
        for choice in ("implicit", "unrolled"):
            assert parse([command, "--differentiation", choice]).differentiation == choice
        with pytest.raises(SystemExit):
            parse([command, "--differentiation", "reverse"])
        assert parse([command]).mode == mode
        assert parse([command, "--mode", "reverse"]).mode == "reverse"
        with pytest.raises(SystemExit):
            parse([command, "--mode", "backward"])
    assert not parse(["sensitivity"]).check and parse(["sensitivity", "--check"]).check
    # what the two defaults make of the preset: the KKT point's solves, or the real-time ones
    from jaxnmpc import nmpc, sensitivity, studies

    kkt, preset = studies.derivative_config("implicit"), nmpc.NMPCConfig.paper()
    settings = {k: float(getattr(kkt, k)) for k in sensitivity.KKT_SOLVES}
    assert settings == sensitivity.KKT_SOLVES and kkt.differentiation == "implicit"
    assert float(kkt.Q) == float(preset.Q) and kkt.Nc == preset.Nc
    unrolled = studies.derivative_config("unrolled")
    assert unrolled.differentiation == "unrolled"
    assert all(float(getattr(unrolled, k)) == float(getattr(preset, k))
               for k in sensitivity.KKT_SOLVES)
    assert studies.derivative_config("implicit", 7).iterations == 7


def test_unrolled_derivatives_keep_the_cache_only_with_the_librarys_compile_options(
        monkeypatch, capsys):
    """Loading the unrolled gradient's executable from the persistent cache segfaults this
    jaxlib when XLA's default CPU emitters built it, not when the library's options did
    (docs/cache.md): without the options such a run has the cache off; an implicit one keeps
    it either way."""
    import jax

    from jaxnmpc import cache, compiler

    seen = []
    monkeypatch.setattr(cli.commands, "cmd_sensitivity",
                        lambda args: seen.append(jax.config.jax_compilation_cache_dir))
    on = str(cache.default_dir())
    try:
        monkeypatch.setenv(compiler.ENV, "1")  # XLA's defaults
        compiler.accepted_options.cache_clear()
        unrolled = ["sensitivity", "--differentiation", "unrolled"]
        assert cli.main(unrolled) == 0
        assert "[cache] off" in capsys.readouterr().out
        assert cli.main(["sensitivity"]) == 0  # implicit
        monkeypatch.delenv(compiler.ENV)
        compiler.accepted_options.cache_clear()
        with_options = bool(compiler.options())
        assert cli.main(unrolled) == 0
        assert ("[cache] off" in capsys.readouterr().out) is not with_options
        assert seen == [None, on, on if with_options else None]
    finally:
        compiler.accepted_options.cache_clear()
        cache.enable_compilation_cache()  # the session's, as before


def test_closed_loop_commands_run_in_the_precision_asked_and_put_it_back(monkeypatch):
    """--precision on every command that runs the closed loop (float32 by default, the
    library's; docs/controller.md, "The loop and round-off"), applied for the command only."""
    import jax
    import jax.numpy as jnp

    from jaxnmpc import cache

    parse = cli.build_parser().parse_args
    for command in (["paper"], ["simulate"], ["sweep", "weights"], ["monte-carlo"], ["oracle"]):
        assert parse(command).precision == "float32"
        assert parse(command + ["--precision", "float64"]).precision == "float64"
        with pytest.raises(SystemExit):
            parse(command + ["--precision", "float16"])
    seen = []
    monkeypatch.setattr(cli.commands, "cmd_simulate",
                        lambda args: seen.append(jnp.result_type(float)))
    before = jax.config.jax_enable_x64
    try:
        for precision in ("float32", "float64"):
            assert cli.main(["simulate", "--precision", precision]) == 0
            assert jax.config.jax_enable_x64 == before
    finally:
        cache.enable_compilation_cache()  # the session's, as before
    assert seen == [jnp.float32, jnp.float64]


BUDGETED = (["paper"], ["simulate"], ["sweep", "weights"], ["sweep", "horizons"],
            ["sensitivity"], ["monte-carlo"], ["tune"], ["oracle"])


class _Reached(Exception):
    """Raised by a stand-in for the work, once it has seen the controller's settings."""


def test_every_closed_loop_command_takes_the_sqp_budget(monkeypatch, tmp_path):
    """--iterations (default the preset's; the differentiating commands' default is None, the
    budget `studies.derivative_config` gives their derivative's solves) is refused below 1,
    naming the flag, and is the budget of the solves the command runs."""
    import jaxnmpc.tune
    from jaxnmpc import cache, nmpc, oracle, paper, sensitivity, sweep

    parse = cli.build_parser().parse_args
    for command in BUDGETED:
        differentiating = command[0] in ("sensitivity", "tune")
        assert parse(command).iterations == (None if differentiating
                                             else nmpc.NMPCConfig.iterations)
        assert parse(command + ["--iterations", "80"]).iterations == 80
    r = subprocess.run([sys.executable, "-m", "jaxnmpc.cli", "monte-carlo", "--iterations", "0"],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "--iterations" in r.stderr and "Traceback" not in r.stderr
    seen = []

    def reached(*args, **kwargs):
        seen.append(next(a for a in (*args, *kwargs.values())
                         if isinstance(a, nmpc.NMPCConfig)).iterations)
        raise _Reached

    for target, name in ((paper, "run_experiment"), (sweep, "sweep"), (sweep, "horizons"),
                         (sensitivity, "sensitivity"), (sweep, "monte_carlo"),
                         (jaxnmpc.tune, "tune"), (oracle, "run")):
        monkeypatch.setattr(target, name, reached)
    # the fewest random scenes: the commands draw them before the stand-in is reached
    few = {"monte-carlo": ["--scenes", "1"], "tune": ["--train", "1", "--held-out", "1"],
           "oracle": ["--scenes", "1"]}
    try:
        for command in BUDGETED:
            with pytest.raises(_Reached):
                cli.main(command + few.get(command[0], []) + ["--iterations", "33", "--out",
                                                               str(tmp_path)])
    finally:
        cache.enable_compilation_cache()  # the session's: the unrolled commands turn it off
    assert seen == [33] * len(BUDGETED)


def test_importing_the_cli_starts_no_backend():
    """A multi-process run must initialise JAX's distributed runtime before any backend starts:
    importing the CLI (and the modules it imports) makes no array."""
    code = ("import jaxnmpc.cli; from jax._src import xla_bridge; "
            "print(len(xla_bridge._backends))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == "0", r.stderr


def test_bench_without_its_extras_says_which_in_one_line(monkeypatch, tmp_path, capsys):
    """No peer installed (the README's plain install): one line naming the extra, status 2,
    before any work (nothing written)."""
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name == "casadi" else real(name, *a))
    assert cli.main(["bench", "--quick", "--out", str(tmp_path / "b")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "casadi" in err and "pip install 'jaxnmpc[bench]'" in err
    assert not (tmp_path / "b" / "results").exists()


@settings(max_examples=6, deadline=None)
@given(Q=st.floats(0.0, 20.0), R=st.floats(0.0, 2.0), d_safe=st.floats(0.0, 0.05),
       noise=st.floats(0.0, 0.02), seed=st.integers(0, 2**31 - 1),
       duration=st.floats(5.8, 6.2), hard=st.booleans())
def test_simulate_flags_property(short_run, tmp_path_factory, Q, R, d_safe, noise, seed,
                                 duration, hard):
    """Any numeric flags on a short run: strict JSON, finite or null. Every duration here rounds
    to short_run's 12 steps and every flag is a traced value, so the closed loop compiled for
    short_run serves every example (no recompilation). `--no-figures`: the metrics alone (the
    figures, 3-4 s a run, are short_run's test)."""
    out = tmp_path_factory.mktemp("simulate")
    argv = ["simulate", "--Q", repr(Q), "--R", repr(R), "--d-safe", repr(d_safe), "--noise",
            repr(noise), "--seed", str(seed), "--duration", repr(duration), "--no-figures",
            "--out", str(out)] + ([] if hard else ["--no-clearance-constraint"])
    assert cli.main(argv) == 0
    assert [p.name for p in out.iterdir()] == ["rectangle_metrics.json"]
    m = strict((out / "rectangle_metrics.json").read_text())
    finite_or_null(m)
    assert m["rms_tracking_error_m"] is None and m["duration_s"] == pytest.approx(6.0)
    assert m["compile_s"] == 0.0  # served by the executable compiled for short_run


def test_peak_rss_is_the_kernel_s_high_water_mark_in_gb():
    """The commands' `peak_rss_GB` is decimal GB of the kernel's own peak (VmHWM, in KiB), not
    GiB (7% less): compared while this process holds 500 MB more, where the two units differ
    by at least 0.035."""
    from jaxnmpc.studies import peak_rss_gb

    held = np.ones(62_500_000)  # 500 MB, touched
    status = Path("/proc/self/status").read_text()
    kib = int(next(line for line in status.splitlines() if line.startswith("VmHWM:")).split()[1])
    assert abs(peak_rss_gb() - kib * 1024 / 1e9) <= 0.01
    del held
