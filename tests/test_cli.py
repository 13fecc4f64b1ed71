"""The ``liverreg`` command line end to end, through subprocesses, on a small box.

The runs are grouped (each start costs a dolfinx import): one in metres from a
gmsh file, one on a permuted mesh with a rigid transform, one in millimetres from
a scene file, one sequence, one failure; the error messages are checked in-process.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import meshio
import numpy as np
import pytest
from conftest import ROOT
from mpi4py import MPI
from scenes import BOX, MATERIALS, make_body, observed_cloud, true_traction

import liverreg as lr
from liverreg import cli, results
from liverreg.targets import TargetInterpolator

pytestmark = pytest.mark.skipif(MPI.COMM_WORLD.size > 1, reason="starts its own processes")

EPS = 1e-7
FIXED = f"box:-1,-1,-1,{EPS},1,1"  # x = 0
LOADED = f"box:0.06,0.01,{BOX[2] - EPS},0.09,0.04,{BOX[2] + EPS}"
MATCHING = f"box:-1,-1,{BOX[2] - EPS},1,1,1"  # the top face


def mm(spec: str) -> str:
    head, vals = spec.split(":")
    return head + ":" + ",".join(repr(1e3 * float(v)) for v in vals.split(","))


def liverreg(*args, env=None, cwd=None):
    exe = Path(sys.executable).with_name("liverreg")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "liverreg.cli"]
    full_env = dict(os.environ)
    full_env.update(env or {})
    return subprocess.run(cmd + [str(a) for a in args], capture_output=True, text=True,
                          env=full_env, cwd=cwd, timeout=300)


@pytest.fixture(scope="module")
def case(box_mesh, tmp_path_factory):
    """The box, the truth, and its inputs in several files and forms."""
    d = tmp_path_factory.mktemp("cli")
    mesh = box_mesh(*BOX, 0.0125)
    body = make_body(mesh)
    model = lr.ForwardModel(body, MATERIALS["linear"])
    control = lr.Control(body, "l2")
    truth = []
    clouds = []
    for k, scale in enumerate((1.0, 1.5, 2.0)):
        c = true_traction(control, (0.0, 100.0 * scale, 200.0 * scale))
        clouds.append(observed_cloud(body, model, control, c, n_per_triangle=2, seed=k))
        truth.append(control.resultant(c))
    points, tets, _, _ = lr.read_mesh_file(mesh)
    rng = np.random.default_rng(1)
    perm = rng.permutation(len(points))  # node i of the new file is node perm[i]
    inv = np.argsort(perm)
    meshio.write(d / "permuted.vtu", meshio.Mesh(points[perm], [("tetra", inv[tets])]))
    meshio.write(d / "mm.vtu", meshio.Mesh(1e3 * points, [("tetra", tets)]))
    c, s = np.cos(0.4), np.sin(0.4)
    T = np.array([[c, 0, s, 0.2], [0, 1, 0, -0.1], [-s, 0, c, 0.05], [0, 0, 0, 1.0]])
    np.savetxt(d / "rigid.txt", T)
    np.savetxt(d / "cloud.txt", clouds[0], header="x y z", comments="")
    moved = clouds[0] @ T[:3, :3].T + T[:3, 3]
    meshio.write(d / "moved.ply", meshio.Mesh(moved, [("triangle", np.array([[0, 1, 2]]))]))
    np.savetxt(d / "cloud-mm.csv", 1e3 * clouds[0], delimiter=",", header="x,y,z", comments="")
    np.save(d / "seq0.npy", clouds[0])
    meshio.write(d / "seq1.vtk", meshio.Mesh(clouds[1], [("vertex", np.arange(len(clouds[1]))
                                                          [:, None])]))
    meshio.write(d / "seq2.vtu", meshio.Mesh(clouds[2], [("vertex", np.arange(len(clouds[2]))
                                                          [:, None])]))
    np.save(d / "truth.npy", np.array(truth))
    return {"dir": d, "mesh": mesh, "perm": perm, "T": T, "points": points, "truth": truth}


@pytest.fixture(scope="module")
def run_m(case):
    """Register in metres from the gmsh file (groups by name and tag), with pictures."""
    d = case["dir"]
    # a fresh JIT cache: the compiler runs, and must not be heard
    proc = liverreg("register", "--mesh", case["mesh"], "--fixed", "tag:2", "--loaded", LOADED,
                    "--matching", "top", "--cloud", d / "cloud.txt", "--young", 5000,
                    "--gtol-rel", 1e-6, "--out", d / "m", "--png",
                    env={"XDG_CACHE_HOME": str(d / "jit-cache")})
    assert proc.returncode == 0, proc.stderr
    return proc, lr.read_result(d / "m")


def test_register_outputs(case, run_m):
    proc, res = run_m
    d, X = case["dir"], case["points"]
    n = len(X)
    for name in ("displacement", "positions", "nodal_forces"):
        assert res[name].shape == (n, 3), name
    assert np.allclose(res["positions"], X + res["displacement"])
    rep = res["report"]
    assert np.allclose(np.sum(res["nodal_forces"], axis=0), rep["force"])
    err = np.linalg.norm(np.array(rep["force"]) - case["truth"][0]) / np.linalg.norm(
        case["truth"][0])
    assert err < 0.1, rep["force"]
    assert rep["success"] and rep["rms_end"] < 1e-2 * rep["rms_start"]
    assert rep["inputs"]["cloud"]["sha256"] == results.file_hash(d / "cloud.txt")
    assert rep["inputs"]["young"] == 5000 and rep["units"]["length"] == "m"
    m = meshio.read(d / "m" / "result.xdmf")
    assert np.allclose(m.points, X) and np.allclose(m.point_data["displacement"],
                                                    res["displacement"])
    for png in ("registration.png", "convergence.png"):
        assert (d / "m" / png).stat().st_size > 10_000
    # what the user sees: a few lines, no blank line, no compiler log
    lines = proc.stdout.splitlines()
    assert 3 <= len(lines) <= 8 and all(ln.strip() for ln in lines), proc.stdout
    assert "|F|" in proc.stdout and "result.xdmf" in proc.stdout
    assert "gcc" not in proc.stderr and "INFO" not in proc.stderr, proc.stderr[:2000]
    assert (d / "jit-cache").is_dir()  # the compiler did run


def test_track_with_a_rigid_transform_and_a_frame_at_rest(case, tmp_path, capsys):
    # the transform every output has composed in is in the report; a step whose true
    # force is zero has no relative error (it printed 1e300 %)
    d, T = case["dir"], case["T"]
    clouds = []
    for k in (0, 1):
        clouds.append(tmp_path / f"moved{k}.npy")
        np.save(clouds[-1], np.load(d / "seq0.npy") @ T[:3, :3].T + T[:3, 3])
    truth = np.array([np.zeros(3), case["truth"][0]])
    np.save(tmp_path / "truth.npy", truth)
    code = cli.main([str(a) for a in [
        "track", "--mesh", case["mesh"], "--fixed", "left", "--loaded", LOADED, "--matching",
        "top", "--clouds", *clouds, "--young", 5000, "--rigid", d / "rigid.txt", "--truth",
        tmp_path / "truth.npy", "--out", tmp_path / "t"]])
    out = capsys.readouterr().out
    assert code == 0
    rep = json.loads((tmp_path / "t" / "report.json").read_text())
    assert np.allclose(rep["rigid_transform"], T)
    err = np.linalg.norm(np.array(rep["forces"]) - truth, axis=1)
    assert np.allclose(rep["force_error"], err)
    assert rep["relative_force_error"][0] is None
    assert rep["relative_force_error"][1] == pytest.approx(err[1] / np.linalg.norm(truth[1]))
    assert "1 step(s) of zero true force" in out and "e+" not in out.split("median")[1], out


def test_robust_loss_reports_the_fit_of_its_points(case, tmp_path, capsys):
    """With a trimmed loss, the RMS distance of the points it fits is reported beside
    that of all points, which its outliers (left out of the fit) keep large."""
    d = case["dir"]
    cloud = np.load(d / "seq0.npy")
    off = cloud.copy()
    off[: len(off) // 25, 2] += 0.02  # 4 % of the points 2 cm above the top face
    np.save(tmp_path / "off.npy", off)
    code = cli.main([str(a) for a in [
        "register", "--mesh", case["mesh"], "--fixed", "left", "--loaded", LOADED,
        "--matching", "top", "--cloud", tmp_path / "off.npy", "--young", 5000, "--gtol-rel",
        1e-6, "--loss", "trimmed", "--trim", 0.05, "--out", tmp_path / "r"]])
    out = capsys.readouterr().out
    assert code == 0
    rep = json.loads((tmp_path / "r" / "report.json").read_text())
    assert rep["rms_fitted_end"] < 0.1 * rep["rms_end"], rep
    assert rep["rms_fitted_end"] < 1e-2 * rep["rms_fitted_start"], rep
    assert f"the trimmed loss fits {rep['rms_fitted_start']:.4g} -> " in out, out


def test_permuted_mesh_and_rigid_transform(case, run_m):
    d, perm, T = case["dir"], case["perm"], case["T"]
    proc = liverreg("register", "--mesh", d / "permuted.vtu", "--fixed", FIXED, "--loaded",
                    LOADED, "--matching", MATCHING, "--cloud", d / "moved.ply", "--young", 5000,
                    "--gtol-rel", 1e-6, "--rigid", d / "rigid.txt", "--out", d / "p", "--quiet")
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout == ""
    ref, got = run_m[1], lr.read_result(d / "p")
    expected = ref["positions"][perm] @ T[:3, :3].T + T[:3, 3]
    assert np.allclose(got["positions"], expected, atol=1e-9)
    assert np.allclose(got["displacement"], expected - case["points"][perm], atol=1e-9)
    # forces, moment and tractions in the cloud's frame too: the same, turned (the moment
    # about the cloud frame's origin)
    R, t = T[:3, :3], T[:3, 3]
    assert np.allclose(got["nodal_forces"], ref["nodal_forces"][perm] @ R.T, atol=1e-9)
    f = np.array(ref["report"]["force"])
    assert np.allclose(got["report"]["force"], R @ f, atol=1e-9)
    assert np.allclose(got["report"]["moment"], R @ np.array(ref["report"]["moment"])
                       + np.cross(t, R @ f), atol=1e-9)
    x = meshio.read(d / "p" / "result.xdmf").point_data["traction"]
    x_ref = meshio.read(d / "m" / "result.xdmf").point_data["traction"]
    assert np.allclose(x, x_ref[perm] @ R.T, atol=1e-6)
    assert got["report"]["frame"].startswith("cloud") and ref["report"]["frame"] == "model"
    assert np.allclose(got["report"]["rigid_transform"], T)


def test_targets_of_a_registration_with_a_pose_given(case, capsys, tmp_path):
    """register --targets on the plain pipeline (in-process): the pose given moves the
    targets onto a truth made by it exactly; the registration's targets are its field at
    them; a target a little outside the mesh is extrapolated, with a warning."""
    d, T = case["dir"], case["T"]
    rng = np.random.default_rng(3)
    inside = rng.uniform(0.1, 0.9, size=(12, 3)) * np.array(BOX)
    outside = np.array([[0.5 * BOX[0], 0.5 * BOX[1], BOX[2] + 0.002]])  # 2 mm above the top
    targets = np.vstack([inside, outside])
    np.savetxt(tmp_path / "t.txt", targets)
    np.save(tmp_path / "tt.npy", targets @ T[:3, :3].T + T[:3, 3])
    code = cli.main([str(a) for a in (
        "register", "--mesh", case["mesh"], "--fixed", FIXED, "--loaded", LOADED, "--matching",
        MATCHING, "--cloud", d / "moved.ply", "--young", 5000, "--rigid", d / "rigid.txt",
        "--max-iter", 20, "--targets", tmp_path / "t.txt", "--targets-true", tmp_path / "tt.npy",
        "--out", tmp_path / "r")])
    out = capsys.readouterr().out
    assert code == 0
    rep = lr.read_result(tmp_path / "r")["report"]
    tg = rep["targets"]
    assert tg["outside"] == 1 and any("outside the mesh" in w for w in rep["warnings"])
    assert tg["tre"]["rigid"]["max"] < 1e-12 and tg["tre"]["none"]["mean"] > 0.1
    assert np.allclose(np.load(tmp_path / "r" / "targets_rigid.npy"), np.load(tmp_path / "tt.npy"))
    body = make_body(case["mesh"])
    got = np.load(tmp_path / "r" / "targets.npy")
    expect = TargetInterpolator(body, targets).from_input_order(
        lr.read_result(tmp_path / "r")["positions"])
    assert np.allclose(got, expect, atol=1e-12)
    # the load moved the targets (the cloud is of a loaded box): by up to the displacement
    moved = np.linalg.norm(got - np.load(tmp_path / "tt.npy"), axis=1)
    assert np.isclose(tg["tre"]["optimal-control"]["max"], moved.max())
    assert 0 < moved.max() <= np.linalg.norm(lr.read_result(tmp_path / "r")["displacement"]
                                             - (case["points"] @ T[:3, :3].T + T[:3, 3]
                                                - case["points"]), axis=1).max() + 1e-12
    assert "the pose given alone" in out and "springs" not in out
    assert not (tmp_path / "r" / "tre.png").exists()  # (no --png)


def test_springs_tuned_for_a_cloud_whose_pose_is_given(case, capsys, tmp_path):
    """--springs auto with --rigid FILE: the synthetic cases it tunes on are aligned and
    registered without a pose (the pose given is this cloud's, not theirs)."""
    d, T = case["dir"], case["T"]
    np.save(tmp_path / "t.npy", np.array(BOX) * np.array([[0.5, 0.5, 0.5], [0.7, 0.4, 0.6]]))
    code = cli.main([str(a) for a in (
        "register", "--mesh", case["mesh"], "--fixed", FIXED, "--loaded", LOADED, "--matching",
        MATCHING, "--cloud", d / "moved.ply", "--young", 5000, "--rigid", d / "rigid.txt",
        "--noise", "auto", "--targets", tmp_path / "t.npy", "--springs", "auto",
        "--out", tmp_path / "r")])
    assert code == 0, capsys.readouterr().err
    sk = lr.read_result(tmp_path / "r")["report"]["springs"]
    assert sk["tuned"]
    # a tuning case moved by this cloud's pose would be off by its 0.2 m shift
    assert max(sk["tuning_tre"].values()) < 0.1 * np.linalg.norm(T[:3, 3]), sk["tuning_tre"]
    # the stiffness used is the one of least target error on them
    best = min(sk["tuning_tre"], key=sk["tuning_tre"].get)
    assert np.isclose(sk["stiffness"], float(best), rtol=1e-5), sk
    # a baseline that cannot run (a cloud too sparse for a density) is left out, said;
    # the registration is kept
    moved = lr.read_cloud(d / "moved.ply")
    np.save(tmp_path / "six.npy", moved[:: max(len(moved) // 6, 1)][:6])
    code = cli.main([str(a) for a in (
        "register", "--mesh", case["mesh"], "--fixed", FIXED, "--loaded", LOADED, "--matching",
        MATCHING, "--cloud", tmp_path / "six.npy", "--young", 5000, "--rigid", d / "rigid.txt",
        "--noise", 1e-4, "--targets", tmp_path / "t.npy", "--springs", "auto",
        "--out", tmp_path / "six")])
    err = capsys.readouterr().err
    assert code == 0, err
    rep = lr.read_result(tmp_path / "six")["report"]
    assert "distinct points" in rep["springs"]["error"] and "left out" in err
    assert "springs" not in rep["targets"]["files"]


def test_millimetres_from_a_scene_file(case, run_m):
    d = case["dir"]
    (d / "scene.toml").write_text(
        'mesh = "mm.vtu"\ncloud = "cloud-mm.csv"\nunits = "mm"\n'
        f'fixed = "{mm(FIXED)}"\nloaded = "{mm(LOADED)}"\nmatching = "{mm(MATCHING)}"\n'
        'young = 5000\npoisson = 0.45\nmaterial = "linear"\ncontrol = "l2"\n'
        'gtol-rel = 1e-6\nyoung_typo_check = 1\n')
    bad = liverreg("register", "--scene", d / "scene.toml", "--out", d / "mm")
    assert bad.returncode != 0 and "young_typo_check" in bad.stderr
    assert len(bad.stderr.strip().splitlines()) == 1 and not (d / "mm").exists()
    text = (d / "scene.toml").read_text().replace("young_typo_check = 1\n", "")
    (d / "scene.toml").write_text(text)
    (d / "scene.toml").write_text(text + "verbose = true\n")  # as --verbose: the log too
    proc = liverreg("register", "--scene", "scene.toml", "--out", "mm", cwd=d)
    assert proc.returncode == 0, proc.stderr
    assert "Phi" in proc.stderr, proc.stderr[-2000:]  # L-BFGS-B's iterations, logged
    ref, got = run_m[1], lr.read_result(d / "mm")
    for name in ("displacement", "positions"):
        assert np.allclose(got[name], 1e3 * ref[name], atol=1e-6), name
    assert np.allclose(got["nodal_forces"], ref["nodal_forces"], atol=1e-9)
    assert np.isclose(got["report"]["rms_end"], 1e3 * ref["report"]["rms_end"], rtol=1e-3,
                      atol=1e-6)
    assert got["report"]["units"]["length"] == "mm"
    assert np.allclose(meshio.read(d / "mm" / "result.xdmf").points, 1e3 * case["points"])


def test_track(case):
    d = case["dir"]
    proc = liverreg("track", "--mesh", case["mesh"], "--fixed", "left", "--loaded", LOADED,
                    "--matching", "top", "--clouds", d / "seq0.npy", d / "seq1.vtk",
                    d / "seq2.vtu", "--young", 5000, "--truth", d / "truth.npy",
                    "--out", d / "t", "--png")
    assert proc.returncode == 0, proc.stderr
    t = d / "t"
    csv = results.read_forces_csv(t / "forces.csv")
    forces = np.column_stack([csv["fx"], csv["fy"], csv["fz"]])
    assert list(csv["step"]) == [0, 1, 2] and np.all(csv["converged"] == 1)
    truth = np.array(case["truth"])
    assert np.all(np.linalg.norm(forces - truth, axis=1) < 0.3 * np.linalg.norm(truth, axis=1))
    n = len(case["points"])
    disp, nf = np.load(t / "displacement.npy"), np.load(t / "nodal_forces.npy")
    assert disp.shape == nf.shape == (3, n, 3)
    assert np.allclose(nf.sum(axis=1), forces, rtol=1e-8, atol=1e-12)
    rep = json.loads((t / "report.json").read_text())
    assert [s["cloud"] for s in rep["steps"]] == [str(d / f) for f in
                                                 ("seq0.npy", "seq1.vtk", "seq2.vtu")]
    assert len(rep["force_error"]) == 3
    with meshio.xdmf.TimeSeriesReader(t / "result.xdmf") as r:
        r.read_points_cells()
        assert r.num_steps == 3
        _, data, _ = r.read_data(2)
        assert np.allclose(data["displacement"], disp[2])
    for png in ("forces.png", "registration.png", "convergence.png"):
        assert (t / png).stat().st_size > 10_000
    assert "force error vs truth" in proc.stdout


def test_a_failed_step_is_written_as_nan(case, tmp_path, capsys, monkeypatch):
    """A step whose solve fails is NaN in every array written (not the rest shape, which
    a pipeline would take for its answer), and the next step goes on."""
    from liverreg.forward import ConvergenceError

    d = case["dir"]
    real = lr.Tracker._register

    def failing(self, k, t0):
        if k == 1:
            raise ConvergenceError("Newton diverged (injected)")
        return real(self, k, t0)

    monkeypatch.setattr(lr.Tracker, "_register", failing)
    code = cli.main([str(a) for a in [
        "track", "--mesh", case["mesh"], "--fixed", "left", "--loaded", LOADED, "--matching",
        "top", "--clouds", d / "seq0.npy", d / "seq1.vtk", d / "seq2.vtu", "--young", 5000,
        "--out", tmp_path / "t"]])
    capsys.readouterr()
    assert code == 0
    res = lr.read_result(tmp_path / "t")
    for name in ("displacement", "positions", "nodal_forces"):
        assert np.isnan(res[name][1]).all(), name
        assert np.isfinite(res[name][[0, 2]]).all(), name
    steps = res["report"]["steps"]
    assert steps[1]["failed"] and not steps[2]["failed"]
    assert steps[2]["cloud"] == str((d / "seq2.vtu").absolute())
    assert {"newton_iterations", "linearisations", "restart", "start_scale"} <= set(steps[2])


def test_track_with_the_h1_control(case):
    # the h1 control from the command line: the same traction, another inner product
    # (at the loaded zone's mesh scale); the forces are recovered as with l2
    d = case["dir"]
    proc = liverreg("track", "--mesh", case["mesh"], "--fixed", "left", "--loaded", LOADED,
                    "--matching", "top", "--clouds", d / "seq0.npy", d / "seq1.vtk",
                    "--young", 5000, "--control", "h1", "--gtol-rel", 1e-6,
                    "--out", d / "t-h1")
    assert proc.returncode == 0, proc.stderr
    csv = results.read_forces_csv(d / "t-h1" / "forces.csv")
    forces = np.column_stack([csv["fx"], csv["fy"], csv["fz"]])
    truth = np.array(case["truth"][:2])
    assert np.all(csv["converged"] == 1)
    assert np.all(np.linalg.norm(forces - truth, axis=1) < 0.1 * np.linalg.norm(truth, axis=1))
    rep = json.loads((d / "t-h1" / "report.json").read_text())
    assert "h1" in json.dumps(rep), "the report names the control"


def test_track_with_a_scaled_start(case, tmp_path):
    # --scale-start: the Tracker's scale_start, in the report's inputs (which a resumed
    # run must match) only when on, and each step's factor in its entry
    d = case["dir"]
    proc = liverreg("track", "--mesh", case["mesh"], "--fixed", "left", "--loaded", LOADED,
                    "--matching", "top", "--clouds", d / "seq0.npy", d / "seq1.vtk",
                    d / "seq2.vtu", "--young", 5000, "--scale-start", "--out", d / "t-scaled")
    assert proc.returncode == 0, proc.stderr
    rep = json.loads((d / "t-scaled" / "report.json").read_text())
    assert rep["inputs"]["scale_start"] is True
    steps = rep["steps"]
    assert steps[0]["start_scale"] is None
    assert any(s["start_scale"] is not None for s in steps[1:]), steps
    csv = results.read_forces_csv(d / "t-scaled" / "forces.csv")
    forces = np.column_stack([csv["fx"], csv["fy"], csv["fz"]])
    truth = np.array(case["truth"][:3])
    assert np.all(np.linalg.norm(forces - truth, axis=1) < 0.15 * np.linalg.norm(truth, axis=1))
    # off, from a scene: not in the inputs, as in a run of a release without the option
    (tmp_path / "scene.toml").write_text("scale_start = false\n")
    proc = liverreg("track", "--scene", tmp_path / "scene.toml", "--mesh", case["mesh"],
                    "--fixed", "left", "--loaded", LOADED, "--matching", "top", "--clouds",
                    d / "seq0.npy", d / "seq1.vtk", "--young", 5000, "--out", tmp_path / "off")
    assert proc.returncode == 0, proc.stderr
    rep = json.loads((tmp_path / "off" / "report.json").read_text())
    assert "scale_start" not in rep["inputs"]
    assert all(s["start_scale"] is None for s in rep["steps"])


def test_the_cli_offers_the_controls_the_library_builds(box_mesh):
    # the parser spells them out (it imports no dolfinx); the library builds them
    assert cli.CONTROLS == lr.control.CONTROLS
    assert tuple(cli.LOSSES) == tuple(lr.misfit.LOSSES)  # (spelt out likewise)
    body = make_body(box_mesh(*BOX, 0.0125))
    built = {name: lr.control.make_control(body, name) for name in cli.CONTROLS}
    assert isinstance(built["h1"], lr.control.SobolevControl)
    assert [c.inner_product for c in built.values()] == list(cli.CONTROLS)
    with pytest.raises(ValueError, match="control must be one of"):
        lr.control.make_control(body, "h2")


def test_a_failed_run_leaves_out_untouched(case, run_m):
    d = case["dir"]
    before = {p.name: results.file_hash(p) for p in (d / "m").iterdir()}
    (d / "nan.txt").write_text("0 0 0\nnan 0 0\n")
    proc = liverreg("register", "--mesh", case["mesh"], "--loaded", LOADED, "--fixed", "left",
                    "--matching", "top", "--cloud", d / "nan.txt", "--young", 5000,
                    "--out", d / "m", "--force")
    assert proc.returncode == 1
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "nan.txt" in lines[0] and "non-finite" in lines[0], proc.stderr
    assert {p.name: results.file_hash(p) for p in (d / "m").iterdir()} == before
    assert not [p for p in d.iterdir() if ".partial-" in p.name]


def _main(capsys, *args) -> tuple[int, str]:
    code = cli.main([str(a) for a in args])
    err = capsys.readouterr().err
    return code, err


def test_demo_without_demos(capsys, tmp_path, monkeypatch):
    # an install without the source tree's demos/ (pip install .): an error, not a
    # "done" after running nothing
    monkeypatch.setattr(cli, "ROOT", tmp_path)
    code, err = _main(capsys, "demo", "--out", tmp_path / "out")
    assert code != 0 and "no demo to run" in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "out").exists()


def test_error_messages(case, run_m, capsys, tmp_path, cap_mesh):  # (d / "m": run_m)
    d, mesh = case["dir"], case["mesh"]
    base = ["register", "--mesh", mesh, "--loaded", LOADED, "--fixed", "left", "--matching",
            "top", "--cloud", d / "cloud.txt", "--young", 5000]
    (tmp_path / "T.txt").write_text("1 0 0 0\n0 2 0 0\n0 0 1 0\n0 0 0 1\n")
    np.save(tmp_path / "flat.npy", np.zeros((4, 2)))
    np.save(tmp_path / "two.npy", np.zeros((2, 3)))
    np.save(tmp_path / "far.npy", case["points"][:3] + 100.0)  # 100 m away
    cloud = np.loadtxt(d / "cloud.txt", skiprows=1)
    np.savetxt(tmp_path / "cm.csv", 1e2 * cloud, delimiter=",", header="x [cm],y [cm],z [cm]",
               comments="")
    np.savetxt(tmp_path / "stray.txt", np.vstack([cloud, [50.0, 0.0, 0.0]]))  # 50 m away
    (tmp_path / "empty.txt").write_text("")
    # a phantom frame's bytes: its node positions and a cloud
    frame = 24 * (len(lr.read_mesh_file(ROOT / "meshes" / "phantom.msh")[0]) + 500)
    np.save(tmp_path / "in-mm.npy", 1e3 * np.loadtxt(d / "cloud.txt", skiprows=1))
    (tmp_path / "cm.toml").write_text(f'mesh = "{mesh}"\ncloud = "{d / "cloud.txt"}"\n'
                                      'units = "cm"\nyoung = 5000\n')
    for args, words in [
        (base + ["--out", d / "m"], ["exists", "--force"]),
        (base + ["--out", d, "--force"], ["holds an input"]),  # the cloud is in it
        # metres said to be millimetres: consistent, but the body is 0.1 mm across
        (base + ["--out", tmp_path / "a", "--units", "mm"], ["--units/--mesh-units"]),
        (["register", "--scene", tmp_path / "cm.toml", "--out", tmp_path / "a"],
         ["units must be one of", "'cm'"]),
        (base[:-2] + ["--out", tmp_path / "a"], ["--young"]),
        (base + ["--out", tmp_path / "a", "--fixed", "lft"], ["lft", "physical group"]),
        (base + ["--out", tmp_path / "a", "--fixed", "tag:99"], ["tag 99"]),
        (base + ["--out", tmp_path / "a", "--loaded", "ball:0,0,0,-1"], ["radius"]),
        (base + ["--out", tmp_path / "a", "--poisson", "0.5"], ["Poisson"]),
        (base + ["--out", tmp_path / "a", "--rigid", tmp_path / "T.txt"], ["not a rigid"]),
        (base + ["--out", tmp_path / "a", "--rigid", "nothing"], ["--rigid", "nothing"]),
        (base + ["--out", tmp_path / "a", "--material", "rubber"], ["invalid choice"]),
        (base + ["--out", tmp_path / "a", "--petsc-options", "lu"], ["--petsc-options"]),
        (base + ["--out", tmp_path / "a", "--petsc-options", '"-ksp_type'],
         ["--petsc-options", "No closing quotation"]),
        # a register result is no track result to resume
        (["track", *base[1:-4], "--young", 5000, "--clouds", d / "cloud.txt",
          d / "cloud.txt", "--out", d / "m", "--resume"], ["no result of liverreg track"]),
        (["mesh", "box", "--lx", "-1", "--out", tmp_path / "b.msh"], ["--lx must be"]),
        (["mesh", "box", "--ly", "nan", "--out", tmp_path / "b.msh"], ["--ly must be"]),
        (["mesh", "cap", "--cut-height", "0.2", "--out", tmp_path / "b.msh"],
         ["--cut-height"]),
        (base + ["--out", tmp_path / "a", "--loaded", "left"], ["fixed zone"]),
        (base + ["--out", tmp_path / "a", "--control", "h1", "--max-traction", "100"],
         ["--max-traction", "h1"]),
        (["register", "--scene", tmp_path / "none.toml", "--out", tmp_path / "a"], ["none.toml"]),
        (["demo", "nosuch"], ["unknown demo"]),
        (base + ["--out", tmp_path / "a", "--trim", "0.2"], ["--trim is for --loss trimmed"]),
        (base + ["--out", tmp_path / "a", "--loss", "huber"],
         ["--loss huber needs --huber-delta"]),
        (base + ["--out", tmp_path / "a", "--loss", "trimmed", "--trim", "1"],
         ["--trim must be in [0, 1)"]),
        (base + ["--out", tmp_path / "a", "--loss", "huber", "--huber-delta", "0"],
         ["--huber-delta must be finite and > 0"]),
        # said in the command line's flags, not the library's keywords
        (base + ["--out", tmp_path / "a", "--loss", "huber", "--huber-delta", "1e-3",
                 "--noise", "auto", "--rigid", "icp"], ["--loss trimmed", "--rigid none"]),
        # a header's unit that is not the one read: refused, not read 10 times too large
        (base[:10] + [tmp_path / "cm.csv"] + base[11:] + ["--out", tmp_path / "a"],
         ["cm.csv", "header gives the coordinates in cm", "read in m", "convert it"]),
        # a point on no part of the organ: said as such (not as other units)
        (base[:10] + [tmp_path / "stray.txt"] + base[11:] + ["--out", tmp_path / "a"],
         ["stray.txt", "1 of", "on no part of the organ", "--loss"]),
        (["synth", "--mesh", mesh, "--out", tmp_path / "a"], ["no fixed, loaded, matching zone"]),
        # every missing zone at once, with the groups the mesh has
        (["register", "--mesh", mesh, "--cloud", d / "cloud.txt", "--young", 5000, "--out",
          tmp_path / "a"], ["no fixed, loaded, matching zone", "its groups are 'left'",
                            "give --fixed --loaded --matching"]),
        # the zone's default name is named as the option (it read as said already)
        (["register", "--mesh", ROOT / "meshes" / "phantom.msh", "--fixed", "loaded",
          "--cloud", d / "cloud.txt", "--young", 5000, "--out", tmp_path / "a"],
         ["--loaded loaded: every node of the loaded zone is in the fixed zone"]),
        # a cloud in metres read in mm: said with the flags given, not Python's
        (["register", "--mesh", mesh, "--fixed", "left", "--loaded", "top", "--matching",
          "top", "--cloud", d / "cloud.txt", "--young", 5000, "--units", "mm", "--mesh-units",
          "m", "--out", tmp_path / "a"],
         ["units do not agree", "read in mm and the mesh in m", "--units"]),
        # millimetres read as metres: refused, not 1e8 points sampled (out of memory)
        (["synth", "--mesh", d / "mm.vtu", "--out", tmp_path / "a"], ["m across",
                                                                       "--mesh-units"]),
        (["synth", "--seed", "-3", "--out", tmp_path / "a"], ["--seed must be >= 0"]),
        (["synth", "sequence", "--coverage", "0.2,0.3", "--out", tmp_path / "a"],
         ["--coverage", "for synth sparse"]),
        (["synth", "--steps", "3", "--out", tmp_path / "a"], ["--steps", "for synth sequence"]),
        (["synth", "sequence", "--steps", "0", "--out", tmp_path / "a"],
         ["--steps must be >= 1"]),
        (["synth", "sequence", "--mesh", mesh, "--fixed", "left", "--matching", "nosuch",
          "--out", tmp_path / "a"], ["--matching nosuch", "neither a physical group"]),
        (["synth", "sequence", "--mesh", mesh, "--matching", "top", "--out", tmp_path / "a"],
         ["no fixed zone", "--fixed"]),
        (["synth", "sequence", "--mesh", cap_mesh(), "--fixed", "flat", "--matching", "cap",
          "--out", tmp_path / "a"], ["no tool fits", "40 mm from the fixed zone",
                                     "SEQUENCE_RECIPE", "edges"]),
        (base[:5] + ["--fixed", tmp_path / "empty.txt"] + base[7:] + ["--out", tmp_path / "a"],
         ["--fixed", "empty.txt", "selects no node of the mesh"]),
        # a selector in other units than the run's: said to be read in --units
        (base[:5] + ["--fixed", "box:100,100,100,200,200,200"] + base[7:] + ["--out",
                                                                            tmp_path / "a"],
         ["--fixed box:100", "selects no node", "read in --units, m"]),
        (["synth", "sequence", "--steps", 10**9, "--out", tmp_path / "a"],
         ["--steps 1000000000", "GiB", f"{cli.SEQUENCE_MEMORY // frame} frames"]),
        # targets and baselines: said before the registration runs
        (base + ["--out", tmp_path / "a", "--targets-true", d / "cloud.txt"],
         ["--targets-true needs --targets"]),
        (base + ["--out", tmp_path / "a", "--targets", tmp_path / "no.npy"],
         ["--targets", "no.npy", "not found"]),
        (base + ["--out", tmp_path / "a", "--targets", tmp_path / "flat.npy"],
         ["--targets", "flat.npy", "wrong shape"]),
        (base + ["--out", tmp_path / "a", "--targets", d / "cloud.txt", "--targets-true",
                 tmp_path / "two.npy"], ["--targets-true", "2 points for the"]),
        (base + ["--out", tmp_path / "a", "--targets", tmp_path / "far.npy"],
         ["--targets", "outside the mesh", "frame and units"]),
        (base + ["--out", tmp_path / "a", "--targets", d / "cloud.txt", "--targets-true",
                 tmp_path / "in-mm.npy"], ["--targets-true", "spread", "--units"]),
        (base + ["--out", tmp_path / "a", "--springs", "3"], ["--springs", "--noise"]),
        (base + ["--out", tmp_path / "a", "--noise", "auto", "--springs", "3"],
         ["--springs", "--targets"]),
        (base + ["--out", tmp_path / "a", "--noise", "auto", "--targets", d / "cloud.txt",
                 "--springs", "3", "--material", "svk"], ["--springs", "linear material"]),
        (base + ["--out", tmp_path / "a", "--noise", "auto", "--targets", d / "cloud.txt",
                 "--springs", "-2"], ["--springs", "finite and > 0"]),
        (base + ["--out", tmp_path / "a", "--noise", "auto", "--targets", d / "cloud.txt",
                 "--springs", "stiff"], ["--springs", "auto or a stiffness"]),
    ]:
        code, err = _main(capsys, *args)
        assert code != 0, args
        assert len(err.strip().splitlines()) == 1, err
        for w in words:
            assert w in err, (w, err)
    assert not (tmp_path / "a").exists()
    code, err = _main(capsys, *base, "--out", tmp_path / "a", "--fixed", "lft", "--debug")
    assert code == 1 and "Traceback" in err
    assert cli.main(["--version"]) == 0 and lr.__version__ in capsys.readouterr().out


def test_synth_sequence_warns_of_a_pull_too_large_for_the_body(tmp_path, box_mesh, capsys):
    """The sequence recipe's pull is a liver's: on a 10 cm box it moves the tool by a large
    share of the body, which synth says (on stderr and in sequence.json), as track would of
    its estimate; the README's case on the phantom is silent (its test)."""
    mesh = box_mesh(0.1, 0.08, 0.08, 0.01)
    code, err = _main(capsys, "synth", "sequence", "--mesh", mesh, "--fixed",
                      "box:-1,-1,-1,0.001,1,1", "--matching", "box:-1,-1,0.079,1,1,1",
                      "--steps", "2", "--young", "4500", "--out", tmp_path / "seq")
    assert code == 0, err
    said = json.loads((tmp_path / "seq" / "sequence.json").read_text())["warnings"]
    assert any("of the body's size" in w and "the recipe moves the tool" in w for w in said)
    assert "the recipe moves the tool" in err


def test_synth_sequence_refuses_a_pull_whose_clouds_track_would_refuse(tmp_path, box_mesh,
                                                                        capsys):
    """On a 4 cm box the recipe's 25-60 mm pull puts the clouds farther from the surface
    at rest than track takes a cloud: synth says so instead of writing a sequence its own
    track command refuses."""
    mesh = box_mesh(0.04, 0.02, 0.02, 0.004)
    code, err = _main(capsys, "synth", "sequence", "--mesh", mesh, "--fixed",
                      "box:-1,-1,-1,0.0001,1,1", "--matching", "box:-1,-1,0.0199,1,1,1",
                      "--steps", "3", "--young", "4500", "--out", tmp_path / "seq")
    assert code == 1 and "track would refuse this sequence: frame 0's cloud is far from the " \
        "matching surface" in err, err
    assert "may be too much for this body" in err and "align it first" not in err
    assert not (tmp_path / "seq").exists()


def test_synth_reads_selectors_in_units():
    """synth's zone selectors are read in --units, as register and track read them (the
    command synth prints repeats them): not in --mesh-units."""
    phantom = ROOT / "meshes" / "phantom.msh"
    points, tets, groups, _ = lr.read_mesh_file(phantom)
    lo, hi = points.min(axis=0), points.mean(axis=0)  # (m) a corner of the body
    in_mm = "box:" + ",".join(repr(1e3 * float(v)) for v in (*lo, *hi))
    args = cli.build_parser().parse_args(["synth", "sequence", "--units", "mm", "--fixed",
                                          in_mm, "--out", "unused"])
    body = cli._synth_inputs(args)[3]
    expected = lr.create_body(points, tets, fixed=lr.Box(tuple(lo), tuple(hi)),
                              matching="matching", groups=groups)
    assert 0 < len(body.zones["fixed"].nodes) < 0.5 * len(points)
    assert np.array_equal(body.zones["fixed"].nodes, expected.zones["fixed"].nodes)
    assert args.mesh_units == "m"  # (the shipped phantom's)


def test_synth_reads_a_mesh_in_units_unless_told(tmp_path):
    """synth reads a --mesh in --units unless --mesh-units says otherwise, as register
    and track do: a mesh in mm with --units mm is the body it is."""
    points, tets, _, _ = lr.read_mesh_file(ROOT / "meshes" / "phantom.msh")
    meshio.write(tmp_path / "mm.vtu", meshio.Mesh(1e3 * points, [("tetra", tets)]))
    meshio.write(tmp_path / "m.vtu", meshio.Mesh(points, [("tetra", tets)]))
    for mesh, extra in (("mm.vtu", []), ("m.vtu", ["--mesh-units", "m"])):
        args = cli.build_parser().parse_args(
            ["synth", "sequence", "--mesh", str(tmp_path / mesh), "--units", "mm", "--fixed",
             "box:-1e9,-1e9,-1e9,1e9,1e9,-40", "--matching", "normal:0,0,1,60", *extra,
             "--out", "unused"])
        body = cli._synth_inputs(args)[3]
        assert np.allclose(body.input_points, points)


def test_a_mesh_unit_said_or_not_is_the_same_run(tmp_path):
    """--mesh-units equal to --units changes nothing: the inputs a resume compares (and
    the report keeps) are the same either way."""
    base = ["track", "--mesh", "m.msh", "--clouds", "c.txt", "--young", "5000",
            "--out", str(tmp_path / "o"), "--units", "mm"]
    said, unsaid = (cli.Settings(cli.build_parser().parse_args(a), track=True).inputs()
                    for a in (base + ["--mesh-units", "mm"], base))
    assert said == unsaid
    other = cli.Settings(cli.build_parser().parse_args(base + ["--mesh-units", "m"]),
                         track=True).inputs()
    assert other != unsaid and other["mesh_units"] == "m"


def test_help_and_mesh_command(capsys, tmp_path):
    for sub in ("register", "track", "synth", "mesh", "demo"):
        assert cli.main([sub, "--help"]) == 0
        out = capsys.readouterr().out
        assert "example:" in out and f"liverreg {sub}" in out
    out = tmp_path / "b.msh"
    args = ["mesh", "box", "--lx", "0.1", "--ly", "0.05", "--lz", "0.05", "--size", "0.025",
            "--out", out]
    assert cli.main([str(a) for a in args]) == 0
    assert "wrote" in capsys.readouterr().out
    points, tets, groups, _ = lr.read_mesh_file(out)
    assert len(tets) > 0 and {"left", "top"} <= set(groups)
    code, err = _main(capsys, *args)
    assert code == 1 and "--force" in err


def test_logging_after_import(tmp_path):
    # a user's logging.basicConfig after the import works (ffcx's handler is gone) and
    # a mesh read prints nothing on stdout
    code = ("import logging, liverreg as lr\nlogging.basicConfig(level=logging.INFO)\n"
            "logging.getLogger('liverreg').info('hello from liverreg')\n"
            f"lr.read_mesh_file({str(ROOT / 'meshes' / 'phantom.msh')!r})\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "hello from liverreg" in proc.stderr
    assert proc.stdout == ""


def test_readme_command_line(data_dir, tmp_path):
    import re

    text = (ROOT / "README.md").read_text()
    block = next(b for b in re.findall(r"```sh\n(.*?)```", text, flags=re.S)
                 if "liverreg register" in b and "D=../shared" in b)
    script = block.replace("D=../shared/data/mestdagh2022/liver", f"D={data_dir / 'liver'}")
    env = dict(os.environ)
    env["PATH"] = str(Path(sys.executable).parent) + os.pathsep + env.get("PATH", "")
    proc = subprocess.run(["bash", "-e", "-c", script], capture_output=True, text=True,
                          env=env, cwd=tmp_path, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    printed = re.search(r"prints `force \[(.*?)\] N`", text).group(1)
    rep = json.loads((tmp_path / "output" / "pc10" / "report.json").read_text())
    assert np.allclose(rep["force"], np.array(printed.split(), float), atol=1e-3)
    assert f"force [{printed}] N" in proc.stdout
    csv = results.read_forces_csv(tmp_path / "output" / "s1" / "forces.csv")
    truth = np.load(data_dir / "liver/sequences/linear/s1/true-forces.npy")
    forces = np.column_stack([csv["fx"], csv["fy"], csv["fz"]])
    assert len(forces) == len(truth) == 50
    assert np.median(np.linalg.norm(forces - truth, axis=1) / np.linalg.norm(truth, axis=1)) \
        < 0.15


def test_readme_sparse_command_line(tmp_path):
    """The README's sparse-data example runs as written and compares what it says."""
    import re

    text = (ROOT / "README.md").read_text()
    block = next(b for b in re.findall(r"```sh\n(.*?)```", text, flags=re.S)
                 if "--targets-true" in b)
    script = block.replace("meshes/phantom.msh", str(ROOT / "meshes" / "phantom.msh"))
    env = dict(os.environ)
    env["PATH"] = str(Path(sys.executable).parent) + os.pathsep + env.get("PATH", "")
    proc = subprocess.run(["bash", "-e", "-c", script], capture_output=True, text=True,
                          env=env, cwd=tmp_path, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    header = (tmp_path / "reg" / "tre.csv").read_text().splitlines()[0]
    assert header == "target,none,rigid,springs,optimal_control"
    for label in ("no registration", "rigid fit alone", "fictive springs", "optimal control"):
        assert label in proc.stdout
    assert (tmp_path / "reg" / "tre.png").stat().st_size > 0


def test_readme_sequence_command_line(tmp_path):
    """The README's synthetic sequence runs as written: synth sequence writes a tool
    pull's clouds (on the deformed matching surface, in --units), true forces and
    admissible zone; the README's track command is the one synth prints; it converges
    and recovers the forces."""
    import glob
    import shlex

    import igl

    text = (ROOT / "README.md").read_text()
    block = next(b for b in re.findall(r"```sh\n(.*?)```", text, flags=re.S)
                 if "synth sequence" in b)
    phantom = ROOT / "meshes" / "phantom.msh"
    script = block.replace("meshes/phantom.msh", str(phantom))
    env = dict(os.environ)
    env["PATH"] = str(Path(sys.executable).parent) + os.pathsep + env.get("PATH", "")
    proc = subprocess.run(["bash", "-e", "-c", script], capture_output=True, text=True,
                          env=env, cwd=tmp_path, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    c = tmp_path / "seq"
    meta = json.loads((c / "sequence.json").read_text())
    steps = meta["steps"]
    assert meta["units"] == "mm" and steps == 5
    assert meta["warnings"] == []  # a pull this body takes (52 mm on 27 cm)
    clouds = sorted(glob.glob(str(c / "pointclouds" / "pc*.txt")))
    assert [Path(f).name for f in clouds] == [f"pc{k:02d}.txt" for k in range(steps)]
    forces = np.load(c / "true-forces.npy")
    positions = np.load(c / "positions.npy")  # mm
    points, tets, groups, _ = lr.read_mesh_file(phantom)
    X = 1e3 * points
    assert forces.shape == (steps, 3) and positions.shape == (steps, len(X), 3)
    assert np.all(np.linalg.norm(forces, axis=1) > 0)
    moved = np.linalg.norm(positions - X, axis=2).max(axis=1)
    assert np.isclose(moved.max(), meta["peak_displacement"]) and moved.min() > 5.0  # mm
    body = lr.create_body(points, tets, groups=groups)
    tris = body.zones["matching"].triangles
    for k, f in enumerate(clouds):  # on the frame's deformed matching surface, to the noise
        cloud = lr.read_cloud(f)
        d2, _, _ = igl.point_mesh_squared_distance(cloud, positions[k], tris)
        assert len(cloud) == meta["points_per_cloud"]
        assert np.sqrt(d2.mean()) < 2 * meta["noise"]
        d0, _, _ = igl.point_mesh_squared_distance(cloud, X, tris)
        assert np.sqrt(d0.mean()) > 5 * meta["noise"]  # (and not on the undeformed one)
    adm, tool = np.load(c / "admissible.npy"), np.load(c / "tool-nodes.npy")
    assert np.isin(tool, adm).all() and np.isin(adm, tris).all()
    r = np.linalg.norm(X[adm] - meta["tool_centre"], axis=1)
    assert r.max() <= meta["admissible_radius"] + 1e-9
    # the README's track command is the one synth printed for its sequence
    printed = next(x for x in proc.stdout.splitlines() if x.startswith("track it: "))

    def options(cmd: str) -> dict:
        words = shlex.split(cmd.replace("\\\n", " "))
        words = words[words.index("track") + 1:]
        opts, key = {}, None
        for w in words:
            if w.startswith("--"):
                key = w
                opts[key] = []
            else:
                opts[key].append(w)
        return {k: v for k, v in opts.items() if k not in ("--out", "--mesh")}

    readme = next(x for x in block.split("\nliverreg ") if x.startswith("track "))
    assert options("liverreg " + readme) == options(printed[len("track it: "):])
    rep = lr.read_result(tmp_path / "tracked")["report"]
    est = np.array([x["force"] for x in rep["steps"]])
    err = np.linalg.norm(est - forces, axis=1) / np.linalg.norm(forces, axis=1)
    assert err.max() < 0.1, err
    assert all(x["converged"] for x in rep["steps"])
    assert (tmp_path / "tracked" / "forces.png").stat().st_size > 0


def test_a_pose_refined_with_the_load_starts_at_the_rigid_stages(tmp_path, capsys):
    """The RMS distance at the start is the elastic stage's start, at the rigid stage's
    pose: not the undeformed model at the pose refined with the load, which it never
    was (2.8 mm there against 0.36 mm)."""
    assert cli.main([str(a) for a in ("synth", "--seed", 5, "--noise", 0.2, "--misalign",
                                      "--units", "mm", "--out", tmp_path / "case")]) == 0
    assert cli.main([str(a) for a in (
        "register", "--mesh", ROOT / "meshes" / "phantom.msh", "--mesh-units", "m", "--cloud",
        tmp_path / "case" / "cloud.xyz", "--units", "mm", "--young", 4500, "--rigid", "icp",
        "--noise", "auto", "--out", tmp_path / "r")]) == 0
    capsys.readouterr()
    rep = lr.read_result(tmp_path / "r")["report"]
    assert rep["iterations"] > 0  # (the pose did move with the load)
    first = rep["sparse"]["rms_history"][0]  # an untrimmed refit of the rigid stage's pose
    assert first <= rep["rms_start"] + 1e-9 and rep["rms_start"] < 1.2 * first, rep["rms_start"]


def test_synth_then_register_with_icp(tmp_path):
    pytest.importorskip("liverreg.synthetic", reason="liverreg.synthetic (issue 8) not here")
    from liverreg.synthetic import SparseCase

    proc = liverreg("synth", "--seed", 2, "--noise", 0.5, "--misalign", "--units", "mm",
                    "--out", tmp_path / "case")
    assert proc.returncode == 0, proc.stderr
    case = SparseCase.load(tmp_path / "case" / "case.npz")
    read = lr.read_cloud(tmp_path / "case" / "cloud.xyz")
    assert np.allclose(read, 1e3 * case.cloud, atol=1e-9)
    assert np.allclose(np.load(tmp_path / "case" / "targets_true.npy"), 1e3 * case.targets_true)
    T = np.loadtxt(tmp_path / "case" / "misalignment.txt")
    assert np.allclose(T[:3, 3], 1e3 * case.misalignment[:3, 3]) and not np.allclose(T, np.eye(4))
    info = json.loads((tmp_path / "case" / "case.json").read_text())
    assert info["noise"] == 0.5 and info["seed"] == 2 and info["metadata_units"] == "m"
    # what made it, to make it again
    assert info["mesh_sha256"] == results.file_hash(ROOT / "meshes" / "phantom.msh")
    assert info["register_command"].startswith("liverreg register --mesh ")
    proc = liverreg("register", "--mesh", ROOT / "meshes" / "phantom.msh", "--cloud",
                    tmp_path / "case" / "cloud.xyz", "--units", "mm", "--mesh-units", "m",
                    "--young", 4500, "--rigid", "icp", "--max-iter", 3, "--out", tmp_path / "r")
    assert proc.returncode == 0, proc.stderr
    res = lr.read_result(tmp_path / "r")
    rep = res["report"]
    assert rep["rigid"]["method"] == "icp" and rep["rigid"]["rms"] < 5.0  # mm
    R = np.array(rep["rigid_transform"])
    X = 1e3 * lr.read_mesh_file(ROOT / "meshes" / "phantom.msh")[0]  # mm
    u = meshio.read(tmp_path / "r" / "result.xdmf").point_data["elastic_displacement"]
    # the positions are the elastic ones moved by the rigid transform found (mm)
    assert np.allclose(res["positions"], (X + u) @ R[:3, :3].T + R[:3, 3])
    assert np.allclose(R[:3, :3].T @ R[:3, :3], np.eye(3), atol=1e-9)
    # the rigid stage brought the model onto the cloud: within a few noise levels
    assert rep["rms_end"] < 3.0
    # the sparse-data pipeline: rigid, then elastic stopped at the estimated noise
    proc = liverreg("register", "--mesh", ROOT / "meshes" / "phantom.msh", "--cloud",
                    tmp_path / "case" / "cloud.xyz", "--units", "mm", "--mesh-units", "m",
                    "--young", 4500, "--rigid", "icp", "--noise", "auto", "--out",
                    tmp_path / "s")
    assert proc.returncode == 0, proc.stderr
    res = lr.read_result(tmp_path / "s")
    rep = res["report"]
    assert rep["sparse"]["noise_estimated"] and 0.25 < rep["sparse"]["noise"] < 1.0  # mm
    # the options that chose the pipeline are among the inputs
    assert rep["inputs"]["noise"] == "auto" and rep["inputs"]["loss"] == "l2"
    assert "discrepancy" in rep["sparse"]["reason"] or "rigid" in rep["sparse"]["reason"]
    R = np.array(rep["rigid_transform"])
    # the rigid stage's own pose is kept too (rigid_transform is refined with the load)
    icp = np.array(rep["rigid"]["transform"])
    assert np.allclose(icp[:3, :3].T @ icp[:3, :3], np.eye(3), atol=1e-9)
    u = meshio.read(tmp_path / "s" / "result.xdmf").point_data["elastic_displacement"]
    assert np.allclose(res["positions"], (X + u) @ R[:3, :3].T + R[:3, 3])
    # it stops at the noise, not below it
    assert rep["rms_end"] > 0.5 * rep["sparse"]["noise"]
    # with the true pose given, the elastic stage runs: the force printed is the report's
    # (the cloud's frame)
    proc = liverreg("register", "--mesh", ROOT / "meshes" / "phantom.msh", "--cloud",
                    tmp_path / "case" / "cloud.xyz", "--units", "mm", "--mesh-units", "m",
                    "--young", 4500, "--rigid", tmp_path / "case" / "misalignment.txt",
                    "--noise", "auto", "--out", tmp_path / "given")
    assert proc.returncode == 0, proc.stderr
    force = np.array(lr.read_result(tmp_path / "given")["report"]["force"])
    printed = np.array(re.search(r"force \[(.*?)\] N", proc.stdout).group(1).split(), float)
    assert np.linalg.norm(force) > 0 and np.allclose(printed, force, rtol=1e-3, atol=1e-4)
    # no noise level: the iteration count cross-validated on patches of the cloud
    proc = liverreg("register", "--mesh", ROOT / "meshes" / "phantom.msh", "--cloud",
                    tmp_path / "case" / "cloud.xyz", "--units", "mm", "--mesh-units", "m",
                    "--young", 4500, "--rigid", "icp", "--noise", "cv", "--max-iter", 8,
                    "--out", tmp_path / "cv")
    assert proc.returncode == 0, proc.stderr
    sp = lr.read_result(tmp_path / "cv")["report"]["sparse"]
    assert sp["reason"].startswith("cross-validation") and sp["noise"] is None
    cv = np.asarray(sp["cross_validation"])  # mm, one per iteration count 0..8
    assert cv.shape == (9,) and len(sp["rms_history"]) == int(np.argmin(cv)) + 1
    assert f"iteration {int(np.argmin(cv))} of 8" in sp["reason"]
    bad = liverreg("register", "--mesh", ROOT / "meshes" / "phantom.msh", "--cloud",
                   tmp_path / "case" / "cloud.xyz", "--units", "mm", "--young", 4500,
                   "--noise", "loud", "--out", tmp_path / "t")
    assert bad.returncode == 1 and "--noise" in bad.stderr and not (tmp_path / "t").exists()


def test_targets_and_baselines_side_by_side(tmp_path):
    """register --targets --targets-true --springs: each method's target positions, their
    errors against the truth, and the picture; the positions are the registered field's
    at the targets (read back from the files written)."""
    pytest.importorskip("matplotlib")
    phantom = ROOT / "meshes" / "phantom.msh"
    proc = liverreg("synth", "--seed", 5, "--noise", 0.5, "--misalign", "--units", "mm",
                    "--out", tmp_path / "case")
    assert proc.returncode == 0, proc.stderr
    c = tmp_path / "case"
    # the true pose given: the rigid baseline is that pose, the rest is deformation
    proc = liverreg("register", "--mesh", phantom, "--mesh-units", "m", "--cloud",
                    c / "cloud.xyz", "--units", "mm", "--young", 4500, "--rigid",
                    c / "misalignment.txt", "--noise", "auto", "--targets", c / "targets.npy",
                    "--targets-true", c / "targets_true.npy", "--springs", 30, "--png",
                    "--out", tmp_path / "r")
    assert proc.returncode == 0, proc.stderr
    r = tmp_path / "r"
    rep = lr.read_result(r)["report"]
    tg = rep["targets"]
    assert tg["count"] == 150 and tg["truth"] and set(tg["tre"]) == {
        "none", "rigid", "springs", "optimal-control"}
    true = np.load(c / "targets_true.npy")
    table = np.loadtxt(r / "tre.csv", delimiter=",", skiprows=1)
    header = (r / "tre.csv").read_text().splitlines()[0].split(",")
    assert header == ["target", "none", "rigid", "springs", "optimal_control"]
    for col, name in enumerate(header[1:], start=1):
        method = name.replace("_", "-")
        x = np.load(c / "targets.npy") if method == "none" else np.load(
            r / tg["files"][method])
        e = np.linalg.norm(x - true, axis=1)
        assert np.allclose(table[:, col], e, rtol=1e-6)
        assert np.isclose(tg["tre"][method]["mean"], e.mean()) and np.isclose(
            tg["tre"][method]["max"], e.max())
    # the registration's targets are its displacement field at them: interpolated from
    # positions.npy (the cloud frame: an affine map commutes with the interpolation)
    body = lr.load_mesh(phantom)
    interp = TargetInterpolator(body, 1e-3 * np.load(c / "targets.npy"))
    expect = 1e3 * interp.from_input_order(1e-3 * np.load(r / "positions.npy"))
    assert np.allclose(np.load(r / "targets.npy"), expect, atol=1e-6)
    # the pose given moves the targets as it says
    T = np.loadtxt(c / "misalignment.txt")
    assert np.allclose(np.load(r / "targets_rigid.npy"),
                       np.load(c / "targets.npy") @ T[:3, :3].T + T[:3, 3])
    # the elastic stage explains deformation the pose alone cannot, and the springs
    # move the targets towards their truth too
    m = {k: v["mean"] for k, v in tg["tre"].items()}
    assert m["optimal-control"] < 0.5 * m["rigid"] < 0.5 * m["none"], m
    assert m["springs"] < m["rigid"], m
    assert rep["springs"]["stiffness"] == 30 and not rep["springs"]["tuned"]
    assert (r / "tre.png").stat().st_size > 0
    assert "optimal control" in proc.stdout and "the pose given alone" in proc.stdout


def test_an_interrupted_track_resumes_with_the_trackers_state_of_its_last_step(
        case, tmp_path, monkeypatch):
    """What a frame starts from besides the control (the trust radius of a hyperelastic
    tracker's linearised steps, a re-based threshold) is kept with every step, and a
    resumed track restores the last completed step's."""
    body = make_body(case["mesh"])
    model = lr.ForwardModel(body, MATERIALS["neohookean"])
    control = lr.Control(body, "l2")
    clouds = []
    for k in range(7):  # (a turning pull: trials cut back at step 4, a radius set)
        t = 1.0 + 0.6 * k
        c = true_traction(control, (150.0 * np.sin(t), 150.0 * np.cos(t), 300.0 * t))
        clouds.append(tmp_path / f"pc{k}.npy")
        np.save(clouds[-1], observed_cloud(body, model, control, c, seed=k))
    args = [str(a) for a in ["track", "--mesh", case["mesh"], "--fixed", "left", "--loaded",
                             LOADED, "--matching", "top", "--material", "neo-hookean",
                             "--young", 5000, "--poisson", 0.45, "--quiet", "--clouds",
                             *clouds, "--out", tmp_path / "cut"]]
    update, restore, seen = lr.Tracker.update, lr.Tracker.restore, {}

    def interrupted(self, cloud, weights=None):
        if len(self.steps) == 5:
            seen["at"] = self.state()
            raise KeyboardInterrupt
        return update(self, cloud, weights)

    def restored(self, state, first_cloud, weights=None):
        seen["given"] = dict(state)
        return restore(self, state, first_cloud, weights)

    monkeypatch.setattr(lr.Tracker, "update", interrupted)
    assert cli.main(args) == 130
    monkeypatch.setattr(lr.Tracker, "update", update)
    monkeypatch.setattr(lr.Tracker, "restore", restored)
    assert cli.main(args + ["--resume"]) == 0
    assert seen["at"]["radius"] is not None  # (a radius the run had set)
    given, at = seen["given"], json.loads(json.dumps(seen["at"]))
    assert np.array_equal(given.pop("current"), at.pop("current")) and given == at


def test_track_checks_every_cloud_before_the_first_frame(case, tmp_path, monkeypatch, capsys):
    """A bad cloud late in a sequence is said before any frame is solved, not after them."""
    d = case["dir"]
    np.savetxt(tmp_path / "far.txt", np.load(d / "seq0.npy") + 5.0)  # 5 m off
    calls = []
    update = lr.Tracker.update
    monkeypatch.setattr(lr.Tracker, "update",
                        lambda self, *a, **k: calls.append(1) or update(self, *a, **k))
    code, err = _main(capsys, "track", "--mesh", case["mesh"], "--fixed", "left", "--loaded",
                      LOADED, "--matching", "top", "--young", 5000, "--clouds", d / "seq0.npy",
                      d / "seq1.vtk", tmp_path / "far.txt", "--out", tmp_path / "t")
    assert code == 1 and "far.txt" in err and "far from the matching surface" in err, err
    assert calls == [] and not (tmp_path / "t").exists()


def test_tracks_cloud_warnings_are_said_once(case, tmp_path, capsys):
    """The check of every cloud ahead of the frames says nothing the frames' own checks
    say again."""
    d = case["dir"]
    c = np.load(d / "seq0.npy")
    np.savetxt(tmp_path / "dup.txt", np.vstack([c, c[:5]]))
    code, err = _main(capsys, "track", "--mesh", case["mesh"], "--fixed", "left", "--loaded",
                      LOADED, "--matching", "top", "--young", 5000, "--clouds", d / "seq0.npy",
                      tmp_path / "dup.txt", "--out", tmp_path / "t")
    assert code == 0, err
    assert err.count("5 duplicated points") == 1, err
    rep = lr.read_result(tmp_path / "t")["report"]
    assert sum("duplicated" in w for w in rep["warnings"]) == 1, rep["warnings"]


def test_a_resumed_track_takes_later_clouds_that_changed(case, tmp_path, monkeypatch):
    """The clouds after the completed steps may be replaced (a bad frame fixed, the
    sequence extended) when a run is resumed; those of the completed steps may not."""
    d = case["dir"]
    clouds = [d / "seq0.npy", d / "seq1.vtk", tmp_path / "third.npy"]
    np.save(clouds[2], lr.read_cloud(d / "seq1.vtk"))  # (a wrong frame: the second's again)
    args = [str(a) for a in ["track", "--mesh", case["mesh"], "--fixed", "left", "--loaded",
                             LOADED, "--matching", "top", "--young", 5000, "--quiet",
                             "--out", tmp_path / "t", "--clouds"]]
    update = lr.Tracker.update

    def interrupted(self, cloud, weights=None):
        if len(self.steps) == 2:
            raise KeyboardInterrupt
        return update(self, cloud, weights)

    monkeypatch.setattr(lr.Tracker, "update", interrupted)
    assert cli.main(args + [str(c) for c in clouds]) == 130
    monkeypatch.setattr(lr.Tracker, "update", update)
    # the first cloud changed: refused
    assert cli.main(args + [str(clouds[2]), str(clouds[1]), str(clouds[2]), "--resume"]) == 1
    # a checkpoint of a release before --loss: the same command, its default, resumes
    state = next(tmp_path.glob(".t.partial-*")) / results.CHECKPOINT / "state.json"
    saved = json.loads(state.read_text())
    assert saved["inputs"].pop("loss") == "l2"
    state.write_text(json.dumps(saved))
    # the third replaced by the second's file, a fourth frame and its truth: resumed
    later = [str(clouds[0]), str(clouds[1]), str(d / "seq2.vtu"), str(d / "seq2.vtu")]
    np.save(tmp_path / "truth.npy", np.array([*case["truth"], case["truth"][2]]))
    assert cli.main(args + later + ["--truth", str(tmp_path / "truth.npy"), "--resume"]) == 0
    rep = lr.read_result(tmp_path / "t")["report"]
    assert [x["cloud"] for x in rep["steps"]] == later
    # as a run of those clouds from the start (to what the stopping rule resolves)
    assert cli.main(args[:-3] + ["--out", str(tmp_path / "whole"), "--truth",
                                 str(tmp_path / "truth.npy"), "--clouds"] + later) == 0
    whole = lr.read_result(tmp_path / "whole")["report"]
    est, ref = (np.array([x["force"] for x in r["steps"]]) for r in (rep, whole))
    assert np.allclose(est, ref, rtol=1e-3, atol=0), (est, ref)


def test_the_body_size_is_that_of_the_nodes_a_tetrahedron_uses(case):
    points, tets, _, _ = lr.read_mesh_file(case["mesh"])
    stray = np.vstack([points, [9.0, 9.0, 9.0]])  # a node no tetrahedron uses, 15 m away
    cli._check_body_size(stray, tets, "m.vtu", "m", "")
    with pytest.raises(cli.CLIError, match="m across"):
        cli._check_body_size(1e3 * points, tets, "m.vtu", "m", "")


def test_quiet_says_nothing_and_keeps_the_warnings(case, tmp_path, capsys):
    d = case["dir"]
    cloud = np.loadtxt(d / "cloud.txt", skiprows=1)
    np.savetxt(tmp_path / "dup.txt", np.vstack([cloud, cloud[:10]]))  # 10 duplicated points
    args = ["register", "--mesh", case["mesh"], "--fixed", "left", "--loaded", LOADED,
            "--matching", "top", "--cloud", tmp_path / "dup.txt", "--young", 5000]
    assert cli.main([str(a) for a in args + ["--out", tmp_path / "q", "--quiet"]]) == 0
    out = capsys.readouterr()
    assert out.out == "" and out.err == "", out
    warnings = json.loads((tmp_path / "q" / "report.json").read_text())["warnings"]
    assert any("duplicated" in w for w in warnings), warnings
    assert cli.main([str(a) for a in args + ["--out", tmp_path / "v"]]) == 0
    assert "duplicated" in capsys.readouterr().err  # (said without --quiet)


def test_stderr_says_each_kind_of_warning_once():
    """A sequence repeats a warning every step with other figures: printed once."""
    import logging

    once = cli._Once()

    def rec(msg):
        return logging.LogRecord("liverreg", logging.WARNING, "", 0, msg, None, None)

    said = [once.filter(rec(m)) for m in (
        "15% of the body's volume has a principal strain beyond 0.1 (largest 0.85)",
        "16% of the body's volume has a principal strain beyond 0.1 (largest 0.88)",
        "3 of 500 points are farther than 6.91 mm from the registered surface",
        "step 4: the forward solve failed at 2 of this frame's trial points",
        "/data/pc01.txt has 5 duplicated points (kept: they weigh twice)",
        "/data/pc02.txt has 10 duplicated points (kept: they weigh twice)",  # another file
        "/data/pc02.txt has 12 duplicated points (kept: they weigh twice)")]
    assert said == [True, False, True, True, True, True, False]
    info = logging.LogRecord("liverreg", logging.INFO, "", 0, "step 1", None, None)
    assert once.filter(info) and once.filter(info)


def test_an_unconverged_register_says_so_once(case, tmp_path, capsys):
    """An iteration limit's reason already says "not converged": the warning says it
    once, not nested in another "not converged (...)"."""
    code, err = _main(capsys, "register", "--mesh", case["mesh"], "--fixed", "left", "--loaded",
                      LOADED, "--matching", "top", "--cloud", case["dir"] / "seq0.npy",
                      "--young", 5000, "--max-iter", 1, "--out", tmp_path / "r")
    assert code == 0
    assert "warning: the iteration limit (1) was reached before the stopping rule" in err, err
    assert err.count("not converged") == 1, err
