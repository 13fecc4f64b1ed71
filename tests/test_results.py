"""Result folders: every file read back, input order, atomic writes; the pictures."""

from __future__ import annotations

import json
from pathlib import Path

import meshio
import numpy as np
import pytest
from mpi4py import MPI
from scenes import BOX, MATERIALS, make_body, observed_cloud, true_traction

import liverreg as lr
from liverreg import plots, results
from liverreg.io import write_xdmf

pytestmark = pytest.mark.skipif(MPI.COMM_WORLD.size > 1, reason="files are checked on rank 0")


@pytest.fixture(scope="module")
def registration(box_mesh):
    path = box_mesh(*BOX, 0.0125)
    body = make_body(path)
    model = lr.ForwardModel(body, MATERIALS["linear"])
    control = lr.Control(body, "l2")
    cloud = observed_cloud(body, model, control, true_traction(control, (0.0, 100.0, 200.0)),
                           n_per_triangle=2)
    rf = lr.ReducedFunctional(model, control, lr.Misfit(body, cloud))
    result = lr.minimize(rf, gtol=1e-6)
    return path, body, control, cloud, result


def test_saved_result_reads_back(registration, tmp_path):
    path, body, control, cloud, result = registration
    c, s = np.cos(0.3), np.sin(0.3)
    rigid = np.array([[c, -s, 0, 0.01], [s, c, 0, -0.02], [0, 0, 1, 0.03], [0, 0, 0, 1.0]])
    out = lr.save_result(tmp_path / "r", result, control, cloud=cloud, rigid=rigid,
                         length_scale=1e-3, length_unit="mm", inputs={"mesh": str(path)})
    back = lr.read_result(out)
    X = body.input_points
    pos = (X + result.displacement) @ rigid[:3, :3].T + rigid[:3, 3]
    assert np.allclose(back["positions"], 1e3 * pos)
    assert np.allclose(back["displacement"], 1e3 * (pos - X))
    # forces, moment (about the origin) and tractions in the cloud's frame, as positions
    R, t = rigid[:3, :3], rigid[:3, 3]
    assert np.allclose(back["nodal_forces"], result.nodal_forces @ R.T)
    rep = back["report"]
    assert np.allclose(rep["force"], R @ result.force)
    assert np.allclose(rep["moment"], R @ control.moment(result.control)
                       + np.cross(t, R @ result.force))
    assert rep["frame"].startswith("cloud")
    assert rep["success"] is result.success and rep["iterations"] == result.iterations
    assert rep["misfit_start"] > rep["misfit_end"] == pytest.approx(result.misfit)
    assert rep["rms_end"] < 1e-2 * rep["rms_start"]  # mm, the elastic fit is near exact
    assert np.allclose(np.array(rep["rigid_transform"])[:3, 3], [10.0, -20.0, 30.0])
    assert rep["units"]["length"] == "mm" and rep["inputs"]["mesh"]["sha256"] == \
        results.file_hash(path)
    assert rep["versions"]["liverreg"] == lr.__version__ and "dolfinx" in rep["versions"]
    assert len(rep["history"]) == result.iterations + 1
    # the ParaView file holds the same arrays, in the same (input) order
    m = meshio.read(out / "result.xdmf")
    assert np.allclose(m.points, 1e3 * X)
    assert np.allclose(m.point_data["displacement"], back["displacement"])
    assert np.allclose(m.point_data["nodal_forces"], result.nodal_forces @ R.T)
    traction = m.point_data["traction"]
    assert np.allclose(traction[control.nodes], result.control.reshape(-1, 3) @ R.T)
    zones = m.point_data["zones"]
    assert np.all(zones[body.zones["fixed"].nodes] & 1) and np.all(zones[control.nodes] & 2)
    file_tets = lr.read_mesh_file(path)[1]
    assert sorted(map(tuple, np.sort(m.cells_dict["tetra"], axis=1))) == \
        sorted(map(tuple, np.sort(file_tets, axis=1)))


def test_a_result_is_saved_with_its_own_control(registration, tmp_path):
    """Another control of the same size would write its own traction, moment and kind."""
    _, body, control, cloud, result = registration
    nodal = lr.Control(body, "nodal")
    assert nodal.size == control.size
    with pytest.raises(ValueError, match="control is not this result's"):
        lr.save_result(tmp_path / "r", result, nodal, cloud=cloud)
    assert not (tmp_path / "r").exists()


def test_output_folder_is_atomic(registration, tmp_path):
    _, _, control, cloud, result = registration
    out = tmp_path / "r"
    with pytest.raises(RuntimeError, match="boom"), results.output_dir(out) as tmp:
        results.save_npy(tmp / "half.npy", np.zeros(3))
        raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []  # neither the result nor a partial folder
    lr.save_result(out, result, control)
    before = json.loads((out / "report.json").read_text())["written"]
    with pytest.raises(FileExistsError, match="--force"):
        lr.save_result(out, result, control)
    with pytest.raises(RuntimeError), results.output_dir(out, force=True):
        raise RuntimeError("a failed run with --force")
    assert json.loads((out / "report.json").read_text())["written"] == before
    (out / "stale.txt").write_text("from an older run")
    lr.save_result(out, result, control, force=True)
    assert not (out / "stale.txt").exists()  # replaced as a whole
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r"]
    # another run wrote the folder meanwhile: not replaced without force, nothing lost
    race = tmp_path / "race"
    with pytest.raises(FileExistsError, match="another run meanwhile"):
        with results.output_dir(race) as tmp:
            results.save_npy(tmp / "mine.npy", np.zeros(3))
            if MPI.COMM_WORLD.rank == 0:
                race.mkdir()
                (race / "theirs.txt").write_text("the other run's")
    assert sorted(p.name for p in race.iterdir()) == ["theirs.txt"]
    kept = MPI.COMM_WORLD.bcast(str(tmp), root=0)
    assert (Path(kept) / "mine.npy").exists()
    # with force too, a folder that is no result (someone's notes) is never replaced
    notes = tmp_path / "notes"
    with pytest.raises(FileExistsError, match="not a liverreg result folder.*meanwhile"):
        with results.output_dir(notes, force=True) as tmp:
            results.save_json(tmp / "report.json", {})
            if MPI.COMM_WORLD.rank == 0:
                notes.mkdir()
                (notes / "mine.txt").write_text("a user's notes")
    assert (notes / "mine.txt").read_text() == "a user's notes"
    # a tracking step is no RegistrationResult: said so (it was an AttributeError)
    step = lr.Tracker(lr.ForwardModel(control.body, MATERIALS["linear"]), control).update(cloud)
    with pytest.raises(TypeError, match="RegistrationResult.*TrackingStep"):
        lr.save_result(tmp_path / "s", step, control)
    assert not (tmp_path / "s").exists()


def test_result_files_have_the_usual_permissions(registration, tmp_path):
    """A result folder and its files get what mkdir and open would give under the
    umask (the temporary names' 0700 and 0600 would lock others out)."""
    import os
    import stat

    _, _, control, cloud, result = registration
    old = os.umask(0o022)
    try:
        out = lr.save_result(tmp_path / "r", result, control)
    finally:
        os.umask(old)
    assert stat.S_IMODE(out.stat().st_mode) == 0o755
    for f in out.iterdir():
        if f.is_file():
            assert stat.S_IMODE(f.stat().st_mode) == 0o644, f.name


def test_resume_replaces_a_result_only_as_a_new_run_would(tmp_path):
    """Resuming puts the result in place of what is there: without force, as a new run,
    an existing folder is refused, the interrupted steps kept."""
    partial = tmp_path / ".res.partial-x"
    (partial / results.CHECKPOINT).mkdir(parents=True)
    np.savez(partial / results.CHECKPOINT / "step-00000.npz", a=np.zeros(1))
    res = tmp_path / "res"
    res.mkdir()
    (res / "my_notes.txt").write_text("mine")
    with pytest.raises(results.OutputExistsError, match="--force"):
        with results.output_dir(res, resume=True):
            pass
    with pytest.raises(results.OutputExistsError, match="not a liverreg result"):
        with results.output_dir(res, resume=True, force=True):
            pass
    assert (res / "my_notes.txt").exists() and partial.exists()


def test_steps_left_by_a_killed_run_are_said(tmp_path, caplog):
    """A partial folder with completed steps that this run does not use (a run killed
    with kill -9 left it) is named, and kept."""
    partial = tmp_path / ".res.partial-old"
    (partial / results.CHECKPOINT).mkdir(parents=True)
    np.savez(partial / results.CHECKPOINT / "step-00000.npz", a=np.zeros(1))
    (tmp_path / ".res.partial-empty").mkdir()  # (no steps: perhaps a run starting now)
    with caplog.at_level("WARNING", logger="liverreg"):
        with results.output_dir(tmp_path / "res") as d:
            (d / "report.json").write_text("{}")
    said = [r.getMessage() for r in caplog.records if "unfinished" in r.getMessage()]
    assert len(said) == 1 and str(partial) in said[0] and "--resume" in said[0], said
    assert "partial-empty" not in said[0]
    assert partial.exists() and (tmp_path / "res" / "report.json").exists()
    caplog.clear()
    with caplog.at_level("WARNING", logger="liverreg"):  # resumed: nothing else is left
        with results.output_dir(tmp_path / "res", resume=True, force=True) as d:
            assert d == partial
    assert not [r for r in caplog.records if "unfinished" in r.getMessage()]


def test_force_replaces_only_a_result_folder_without_inputs(tmp_path, monkeypatch):
    """``force`` replaces a folder as a whole: never one that is not a result folder,
    holds an input of the run, or holds the working folder (the user's data would go)."""
    data = tmp_path / "data"
    data.mkdir()
    (data / "cloud.txt").write_text("0 0 0\n")
    (data / "notes.txt").write_text("mine")

    def replace(path, **kw):
        with results.output_dir(path, force=True, **kw) as tmp:
            (tmp / "report.json").write_text("{}")

    (tmp_path / "report.json").write_text("{}")  # a result folder, holding data/
    for path, kw, words in [
        (data, {}, "not a liverreg result folder"),
        (tmp_path, {"inputs": [data / "cloud.txt"]}, "holds an input"),
    ]:
        with pytest.raises(results.OutputExistsError, match=words):
            replace(path, **kw)
        assert (data / "cloud.txt").exists() and (data / "notes.txt").exists()
    monkeypatch.chdir(data)
    (data / "report.json").write_text("{}")
    with pytest.raises(results.OutputExistsError, match="working folder"):
        replace(data)
    with pytest.raises(results.OutputExistsError, match="working folder"):
        replace(tmp_path)
    assert (data / "notes.txt").exists()
    monkeypatch.chdir(tmp_path.parent)
    replace(data)  # a result folder now, holding no input of this run: replaced
    assert sorted(p.name for p in data.iterdir()) == ["report.json"]
    # what each command marks its folder with: register and track, synth, synth sequence
    for marker in ("report.json", "case.json", "sequence.json"):
        made = tmp_path / f"made-{marker}"
        made.mkdir()
        (made / marker).write_text("{}")
        (made / "pc00.txt").write_text("0 0 0\n")
        replace(made)
        assert sorted(p.name for p in made.iterdir()) == ["report.json"]


def test_write_xdmf_is_in_input_order(registration, tmp_path):
    path, body, control, _, result = registration
    u = body.function(result.displacement, name="displacement")
    write_xdmf(tmp_path / "u.xdmf", body, u)
    m = meshio.read(tmp_path / "u.xdmf")
    assert np.allclose(m.points, body.input_points)
    assert np.allclose(m.point_data["displacement"], result.displacement)


def test_forces_csv_and_series(registration, tmp_path):
    _, body, _, _, result = registration
    csv = results.ForcesCSV(tmp_path / "forces.csv")
    forces = np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])
    for k, f in enumerate(forces):
        csv.append(k, f, 10 + k, 5 + k, 0.5, 1e-9, k == 0)
    back = results.read_forces_csv(tmp_path / "forces.csv")
    assert np.allclose(np.column_stack([back["fx"], back["fy"], back["fz"]]), forces)
    assert np.allclose(back["norm"], np.linalg.norm(forces, axis=1))
    assert list(back["converged"]) == [1, 0] and list(back["evaluations"]) == [10, 11]
    tets = body.input_cells
    steps = [{"displacement": k * result.displacement} for k in range(3)]
    results.write_series_xdmf(tmp_path / "s.xdmf", body.input_points, tets, steps)
    assert (tmp_path / "s.h5").exists()
    with meshio.xdmf.TimeSeriesReader(tmp_path / "s.xdmf") as r:
        points, _ = r.read_points_cells()
        assert np.allclose(points, body.input_points)
        for k in range(r.num_steps):
            t, data, _ = r.read_data(k)
            assert np.allclose(data["displacement"], t * result.displacement)


def test_pictures(registration, tmp_path):
    path, body, control, cloud, result = registration
    from liverreg.zones import boundary_triangles

    tets = lr.read_mesh_file(path)[1]
    for p in (plots.plot_registration(tmp_path / "r.png", body.input_points,
                                      result.displacement, body.zones["matching"].triangles,
                                      boundary_triangles(tets)[0], cloud, result.nodal_forces),
              plots.plot_convergence(tmp_path / "c.png", result.history),
              plots.plot_forces(tmp_path / "f.png", [result.force, 2 * result.force],
                                truth=[result.force, result.force])):
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 10_000
    with pytest.raises(ValueError, match="rows"):
        plots.plot_forces(tmp_path / "x.png", [result.force], truth=np.zeros((2, 3)))
    e = np.random.default_rng(0).uniform(0, 3, size=(2, 20))
    for errors in ({"rigid": e[0], "registration": e[1]}, {"registration": e[1]}):
        p = plots.plot_target_errors(tmp_path / "t.png", errors, unit="mm")
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 10_000
    with pytest.raises(ValueError, match="same targets"):
        plots.plot_target_errors(tmp_path / "y.png", {"a": e[0], "b": e[1][:5]})
    with pytest.raises(ValueError, match="at least one"):
        plots.plot_target_errors(tmp_path / "y.png", {})
