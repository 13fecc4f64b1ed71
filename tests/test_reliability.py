"""Reliability: bad inputs, solver faults, interrupted sequences and MPI (issue 9).

The bad inputs are the catalogue of benchmarks/robustness.py, run in-process
through ``liverreg.cli.main``: each error is one line naming the input, a non-zero
exit and nothing written; each tolerated input runs and says so in report.json.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from conftest import ROOT
from mpi4py import MPI
from scenes import make_body, observed_cloud, true_traction

import liverreg as lr
from liverreg import optimize, results

sys.path.insert(0, str(ROOT / "benchmarks"))
import robustness  # noqa: E402

pytestmark = pytest.mark.skipif(MPI.COMM_WORLD.size > 1, reason="starts its own processes")


def _env() -> dict:
    env = dict(os.environ)
    if os.geteuid() == 0:  # OpenMPI refuses root unless told twice (CI, containers)
        env.setdefault("OMPI_ALLOW_RUN_AS_ROOT", "1")
        env.setdefault("OMPI_ALLOW_RUN_AS_ROOT_CONFIRM", "1")
    env.setdefault("OMPI_MCA_rmaps_base_oversubscribe", "1")
    env.setdefault("PRTE_MCA_rmaps_default_mapping_policy", ":oversubscribe")
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    env.setdefault("OMP_NUM_THREADS", "1")
    return env


# -- bad inputs ----------------------------------------------------------------------------
def test_every_bad_input(tmp_path):
    case = robustness.make_case(tmp_path / "case")
    rows = [robustness.try_bad_input(case, c, tmp_path / f"out{k}")
            for k, c in enumerate(robustness.bad_input_cases(case))]
    bad = [(r["what"], r["exit"], r["stderr"], r["warnings"]) for r in rows if not r["ok"]]
    assert not bad, bad
    kinds = {r["kind"] for r in rows}
    assert kinds == {"error", "warning"} and len(rows) >= 30
    # the errors are errors, the tolerated inputs wrote their result and a warnings list
    for r in rows:
        if r["kind"] == "error":
            assert r["exit"] != 0 and not r["written"] and "error:" in r["stderr"][-1], r
        else:
            assert r["exit"] == 0 and isinstance(r["warnings"], list), r
    # a sequence: a bad cloud among good ones is refused before any step is run
    d = case["dir"]
    args = robustness.track_args(case, [d / "cloud.txt", d / "nan.txt", d / "cloud.txt"],
                                 tmp_path / "t", loaded=robustness.LOADED)
    code, _, err = robustness.run_cli(args)
    assert code == 1 and len(err.strip().splitlines()) == 1 and "nan.txt" in err, err
    assert not [p for p in tmp_path.iterdir() if p.name.startswith((".t.", "t"))]


# -- solver faults -------------------------------------------------------------------------
@pytest.fixture(scope="module")
def hyperelastic(box_mesh):
    body = make_body(box_mesh(0.1, 0.05, 0.05, 0.0125))
    control = lr.Control(body, "l2")
    truth = true_traction(control, (0.0, 150.0, 400.0))
    gen = lr.ForwardModel(body, lr.NeoHookean(5000.0, 0.45))
    cloud = observed_cloud(body, gen, control, truth)
    return body, control, truth, cloud


def _rf(hyperelastic, **model_options):
    body, control, truth, cloud = hyperelastic
    model = lr.ForwardModel(body, lr.NeoHookean(5000.0, 0.45), **model_options)
    return lr.ReducedFunctional(model, control, lr.Misfit(body, cloud), reduced_operator=False)


def test_newton_failure_at_a_trial_point_backtracks(hyperelastic, monkeypatch):
    body, control, truth, cloud = hyperelastic
    # no load stepping and a first trial 30 times too long: Newton fails there
    first = 30 * np.linalg.norm(control.to_optimizer(truth))
    f_true = control.resultant(truth)
    rf = _rf(hyperelastic, max_load_steps=1)
    res = lr.minimize(rf, gtol=1e-6, maxiter=100, first_step=first)
    assert res.success, res.reason
    # the state returned is that of the control returned, not a failed one
    fresh = lr.ForwardModel(body, rf.model.material)
    expected = fresh.solve(control.load(res.control)).x.array.reshape(-1, 3)
    assert np.allclose(res.displacement, body.to_input_order(expected), atol=1e-10)
    assert any("failed at" in w and "trial point" in w for w in res.warnings), res.warnings
    assert np.linalg.norm(res.force - f_true) < 0.02 * np.linalg.norm(f_true)
    # what it did before: stop at the start, unconverged
    monkeypatch.setattr(optimize, "BACKTRACK_ON_FAILURE", False)
    old = lr.minimize(_rf(hyperelastic, max_load_steps=1), gtol=1e-6, maxiter=100,
                      first_step=first)
    assert not old.success and old.iterations == 0


def test_a_failed_state_is_never_converged(hyperelastic):
    # no Newton iteration allowed, no load steps: every trial away from zero fails
    res = lr.minimize(_rf(hyperelastic, max_load_steps=1, petsc_options={"snes_max_it": 0}),
                      gtol=1e-6, maxiter=50)
    assert not res.success and "forward solve failed" in res.reason, res.reason
    assert np.abs(res.force).max() < 1e-6  # it could not move: nothing claimed
    assert np.all(np.isfinite(res.displacement))


# -- interrupted sequences -----------------------------------------------------------------
def _cmd(args):
    return robustness._liverreg_cmd() + [str(a) for a in args]


def test_sigterm_is_taken_as_an_interrupt(tmp_path):
    # a scheduler's or timeout's stop: track keeps its completed steps (exit 143, said
    # on stderr)
    case, clouds = robustness.make_sequence(tmp_path, 12)
    env, out = _env(), tmp_path / "t"
    p = subprocess.Popen(_cmd(robustness.track_args(case, clouds, out)),
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env, text=True)
    deadline = time.monotonic() + 120
    while p.poll() is None and robustness._completed_steps(out)[1] < 2 \
            and time.monotonic() < deadline:
        time.sleep(0.002)
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=120)
    # (else it ended before the signal, or as it exited: after main() put the default
    # handler back, the signal kills it, -15, with the result whole)
    if not (p.returncode in (0, -signal.SIGTERM) and out.exists()):
        assert p.returncode == 143 and "terminated" in err and "--resume" in err, err
        assert robustness._completed_steps(out)[1] >= 2 and not out.exists()


def test_sigterm_in_register_leaves_nothing(tmp_path, monkeypatch):
    # (in-process: a registration of the test box ends before a signal from outside)
    from liverreg import cli

    case, clouds = robustness.make_sequence(tmp_path, 6)
    evaluate = lr.ReducedFunctional.evaluate

    def terminated(self, c):
        os.kill(os.getpid(), signal.SIGTERM)  # delivered here, in the main thread
        return evaluate(self, c)

    monkeypatch.setattr(lr.ReducedFunctional, "evaluate", terminated)
    r = tmp_path / "r"
    before = signal.getsignal(signal.SIGTERM)
    code = cli.main([str(a) for a in [
        "register", "--mesh", case["mesh"], "--fixed", "left", "--loaded",
        robustness.LOADED_COARSE, "--matching", "top", "--young", 5000, "--cloud", clouds[3],
        "--out", r, "--quiet"]])
    assert code == 143 and not r.exists() and not list(tmp_path.glob(".r.partial-*"))
    assert signal.getsignal(signal.SIGTERM) == before  # put back for the caller


def test_track_killed_then_resumed(tmp_path):
    case, clouds = robustness.make_sequence(tmp_path, 12)
    ref, out = tmp_path / "ref", tmp_path / "killed"
    env = _env()
    p = subprocess.run(_cmd(robustness.track_args(case, clouds, ref)), capture_output=True,
                       text=True, env=env, timeout=300)
    assert p.returncode == 0, p.stderr
    assert not (ref / results.CHECKPOINT).exists()  # a complete result holds no checkpoint
    args = robustness.track_args(case, clouds, out)
    p = subprocess.Popen(_cmd(args), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                         env=env)
    deadline = time.monotonic() + 120
    while p.poll() is None and robustness._completed_steps(out)[0] < 3 \
            and time.monotonic() < deadline:
        time.sleep(0.002)
    p.send_signal(signal.SIGKILL)
    p.wait()
    rows, files = robustness._completed_steps(out)
    assert 3 <= files < 12 and files >= rows, (rows, files)  # killed mid-run, nothing lost
    assert not out.exists()
    # other inputs: refused (a completed step's cloud changed; fewer clouds than the
    # completed steps), and the completed steps stay
    swapped = robustness.track_args(case, [clouds[1], clouds[0], *clouds[2:]], out)
    for other in (swapped, args[:-(12 - files + 1)]):
        bad = subprocess.run(_cmd(other + ["--resume"]), capture_output=True, text=True,
                             env=env, timeout=300)
        assert bad.returncode != 0 and "--resume" in bad.stderr and "clouds" in bad.stderr
        assert robustness._completed_steps(out)[1] == files
    # resumed, then interrupted by Ctrl-C (SIGINT): exit 130, the steps kept and named
    p = subprocess.Popen(_cmd(args + ["--resume"]), stdout=subprocess.DEVNULL,
                         stderr=subprocess.PIPE, env=env, text=True)
    while p.poll() is None and robustness._completed_steps(out)[0] < files + 2 \
            and time.monotonic() < deadline:
        time.sleep(0.002)
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=120)
    # (on a busy machine the run can end before the signal arrives: then it is complete)
    if not (p.returncode == 0 and out.exists()):
        assert p.returncode == 130 and "--resume" in err, err
        rows, files = robustness._completed_steps(out)
        assert files >= rows and not out.exists()
        p = subprocess.run(_cmd(args + ["--resume"]), capture_output=True, text=True,
                           env=env, timeout=300)
        assert p.returncode == 0, p.stderr
    a, b = results.read_forces_csv(ref / "forces.csv"), results.read_forces_csv(
        out / "forces.csv")
    assert list(b["step"]) == list(range(12))
    for k in ("fx", "fy", "fz", "misfit", "iterations"):
        assert np.allclose(a[k], b[k], rtol=1e-10, atol=0), k
    for name in ("displacement", "nodal_forces"):
        assert np.allclose(np.load(ref / f"{name}.npy"), np.load(out / f"{name}.npy"),
                           rtol=1e-10, atol=1e-14), name
    rep = json.loads((out / "report.json").read_text())
    assert rep.get("resumed_at_step", 12) == files and isinstance(rep["warnings"], list)
    assert [s["step"] for s in rep["steps"]] == list(range(12))
    assert not list(tmp_path.glob(".killed.partial-*"))
    before = results.file_hash(out / "report.json")
    again = subprocess.run(_cmd([a for a in args if a != "--quiet"] + ["--resume"]),
                           capture_output=True, text=True, env=env, timeout=300)
    assert again.returncode == 0 and "nothing to do" in again.stdout, again.stderr
    assert results.file_hash(out / "report.json") == before
    # complete, but of other inputs: refused, not called done
    other = subprocess.run(_cmd(args[:-1] + ["--resume"]), capture_output=True, text=True,
                           env=env, timeout=300)
    assert other.returncode != 0 and "other inputs" in other.stderr, other.stderr
    assert results.file_hash(out / "report.json") == before


# -- MPI -----------------------------------------------------------------------------------
@pytest.mark.mpi
@pytest.mark.skipif(shutil.which("mpirun") is None, reason="no mpirun on PATH")
def test_cli_on_two_ranks_gives_the_serial_answer(tmp_path):
    # a cloud on every free face: a well-determined problem, whose minimiser does not
    # depend on round-off (on the top face alone, the tangential traction is barely
    # seen, and the ranks' other summation order moves the iterate by ~1e-7)
    seen = "box:0.001,-1,-1,1,1,1"
    case, clouds = robustness.make_sequence(tmp_path, 3, per_triangle=2, matching=seen)
    env = _env()
    reg = ["register", "--mesh", case["mesh"], "--fixed", "left", "--loaded",
           robustness.LOADED_COARSE, "--matching", seen, "--cloud", clouds[2], "--young",
           5000, "--gtol-rel", 1e-8, "--quiet"]
    for name, mpi in (("serial", []), ("par", ["mpirun", "-n", "2"])):
        for args in (reg + ["--out", tmp_path / f"r-{name}"],
                     robustness.track_args(case, clouds, tmp_path / f"t-{name}", seen)):
            args = [a for a in args if a != "--quiet"]
            p = subprocess.run(mpi + _cmd(args), capture_output=True, text=True, env=env,
                               cwd=tmp_path, timeout=600)
            assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-3000:]
            assert p.stdout.count("wrote ") == 1, p.stdout  # written once, said once
    for kind in ("r", "t"):
        a, b = (results.read_result(tmp_path / f"{kind}-{n}") for n in ("serial", "par"))
        for name in ("displacement", "nodal_forces"):
            scale = np.abs(a[name]).max()
            assert np.abs(a[name] - b[name]).max() < 1e-8 * scale, (kind, name)
        fa = np.array(a["report"]["forces" if kind == "t" else "force"])
        fb = np.array(b["report"]["forces" if kind == "t" else "force"])
        assert np.abs(fa - fb).max() < 1e-8 * np.abs(fa).max(), kind
    assert not list(tmp_path.glob(".*partial-*"))


@pytest.mark.parametrize("material", ["linear", "neohookean"])
def test_a_cloud_fitted_to_round_off_is_converged(box_mesh, material):
    # a noise-free cloud of the undeformed surface: the force is zero, and L-BFGS-B's
    # line search finds no decrease at a round-off gradient: converged, not "abnormal"
    from scenes import MATERIALS

    body = make_body(box_mesh(0.1, 0.05, 0.05, 0.0125))
    model = lr.ForwardModel(body, MATERIALS[material])
    control = lr.Control(body, "l2")
    cloud = observed_cloud(body, model, control, np.zeros(control.size), n_per_triangle=2)
    res = lr.minimize(lr.ReducedFunctional(model, control, lr.Misfit(body, cloud)))
    assert res.success and np.abs(res.force).max() < 1e-12, res.reason
    assert res.reason.startswith(("the cloud is fitted to round-off", "CONVERGENCE")), res.reason
