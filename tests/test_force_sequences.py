"""Synthetic force sequences (the held-out cases of issue 6): what they say they are."""

from __future__ import annotations

import json

import igl
import numpy as np
import pytest
from mpi4py import MPI
from scenes import BOX, MATERIALS

import liverreg as lr
from liverreg.synthetic import admissible_nodes, generate_force_sequence

#: the published recipe shrunk to a 10 cm beam clamped at x = 0, seen from the top
RECIPE = {"tool_radius": (0.013, 0.016), "fixed_clearance": 0.05,
          "tool_displacement": (0.003, 0.005), "points": 200}
STEPS = 5

pytestmark = pytest.mark.skipif(MPI.COMM_WORLD.size > 1, reason="generated on one rank")


@pytest.fixture(scope="module")
def beam_mesh(box_mesh):
    points, tets, groups, _ = lr.read_mesh_file(box_mesh(*BOX, 0.0125))
    fixed = np.flatnonzero(points[:, 0] <= 1e-9)
    return points, tets, fixed, groups["top"]


@pytest.fixture(scope="module")
def sequence(beam_mesh):
    return generate_force_sequence(*beam_mesh, MATERIALS["neohookean"], seed=3, steps=STEPS,
                                   recipe=RECIPE)


def test_a_sequence_is_a_function_of_its_seed(beam_mesh, sequence):
    again = generate_force_sequence(*beam_mesh, MATERIALS["neohookean"], seed=3, steps=STEPS,
                                    recipe=RECIPE)
    other = generate_force_sequence(*beam_mesh, MATERIALS["neohookean"], seed=4, steps=STEPS,
                                    recipe=RECIPE)
    # to a nanometre, not bit for bit: the solves' BLAS and MUMPS may thread (a
    # Debian 13 CI run under load once differed in the last digits)
    assert np.allclose(again.clouds, sequence.clouds, rtol=0, atol=1e-9)  # a nanometre
    assert np.allclose(again.forces, sequence.forces, rtol=1e-9, atol=0)
    assert not np.allclose(other.forces, sequence.forces)


def test_states_are_equilibria_of_the_forces_spread_over_the_tool(beam_mesh, sequence):
    points, tets, fixed, top = beam_mesh
    tool = sequence.tool_nodes
    centre, r = sequence.tool_centre, sequence.tool_radius
    assert np.all(np.linalg.norm(points[tool] - centre, axis=1) <= r)
    assert np.all(np.isin(tool, top)) and not np.isin(tool, fixed).any()
    body = lr.create_body(points, tets, fixed=fixed, loaded=tool, matching=top)
    model = lr.ForwardModel(body, MATERIALS["neohookean"])
    control = lr.Control(body, "nodal")
    for k in (0, STEPS - 1):
        share = np.tile(sequence.forces[k] / len(control.nodes), (len(control.nodes), 1))
        assert np.allclose(control.resultant(share.ravel()), sequence.forces[k])
        model.solve(control.load(share.ravel()))
        X = points + body.to_input_order(model.u.x.array.reshape(-1, 3))
        assert np.abs(X - sequence.positions[k]).max() <= 1e-8 * np.abs(X - points).max()
    traj = sequence.metadata["trajectory"]
    move = np.linalg.norm((sequence.positions[0] - points)[tool].mean(axis=0))
    assert move == pytest.approx(traj["tool_displacement"], rel=2e-3)
    assert np.linalg.norm(sequence.forces[0]) == pytest.approx(traj["first_force_N"])
    lo, hi = RECIPE["tool_displacement"]
    assert lo <= traj["tool_displacement"] <= hi


def test_clouds_lie_on_the_deformed_matching_surface(beam_mesh, sequence):
    points, _, _, top = beam_mesh
    for k, cloud in enumerate(sequence.clouds):
        assert cloud.shape == (RECIPE["points"], 3)
        d2, _, _ = igl.point_mesh_squared_distance(cloud, sequence.positions[k],
                                                   top.astype(np.int64))
        assert np.sqrt(d2).max() <= 1e-12
        # off the reference surface: the clouds see the deformation
        d0, _, _ = igl.point_mesh_squared_distance(cloud, points, top.astype(np.int64))
        assert np.sqrt(d0).max() > 0.2 * RECIPE["tool_displacement"][0]
    # drawn afresh each frame, on a patch around the tool
    assert not np.allclose(sequence.clouds[0], sequence.clouds[1])
    near = np.linalg.norm(sequence.clouds[0] - sequence.tool_centre, axis=1).min()
    assert near <= sequence.tool_radius


@pytest.mark.parametrize("release", [True, False])
def test_trajectories_turn_and_grow_or_let_go(beam_mesh, release):
    recipe = dict(RECIPE, release=1.0 if release else 0.0, turn=(30.0, 30.0),
                  growth=(1.5, 1.5))
    seq = generate_force_sequence(*beam_mesh, MATERIALS["linear"], seed=1, steps=STEPS,
                                  recipe=recipe)
    f = seq.forces
    cos = f[0] @ f[-2] / np.linalg.norm(f[0]) / np.linalg.norm(f[-2])
    assert np.degrees(np.arccos(cos)) == pytest.approx(30.0 * (STEPS - 2) / (STEPS - 1))
    size = np.linalg.norm(f, axis=1)
    if release:
        assert size[-1] == 0.0 and np.all(np.diff(size) < 0)
    else:
        assert size[-1] == pytest.approx(1.5 * size[0])


def test_saved_in_the_published_layout(beam_mesh, sequence, tmp_path):
    points, _, _, top = beam_mesh
    adm = admissible_nodes(points, top, sequence.tool_centre, 1.5 * sequence.tool_radius)
    assert np.all(np.isin(sequence.tool_nodes, adm)) and len(adm) > len(sequence.tool_nodes)
    sequence.save(tmp_path, admissible=adm)
    assert np.array_equal(np.load(tmp_path / "forces-vertices-remeshed.npy"), adm)
    assert np.array_equal(np.load(tmp_path / "true-forces.npy"), sequence.forces)
    assert np.allclose(np.loadtxt(tmp_path / "pointclouds" / "pc00.txt"), sequence.clouds[0])
    assert len(list((tmp_path / "pointclouds").glob("pc*.txt"))) == STEPS
    assert np.array_equal(np.loadtxt(tmp_path / "tool-vertices-default.txt", dtype=int),
                          sequence.tool_nodes)
    assert json.loads((tmp_path / "metadata.json").read_text())["seed"] == 3


def test_bad_input_is_refused(beam_mesh):
    with pytest.raises(ValueError, match="steps"):
        generate_force_sequence(*beam_mesh, MATERIALS["linear"], seed=1, steps=0, recipe=RECIPE)
    with pytest.raises(ValueError, match="needs more than"):
        generate_force_sequence(*beam_mesh, MATERIALS["linear"], seed=1, steps=2,
                                recipe=dict(RECIPE, max_force=1e-6))
    with pytest.raises(ValueError, match="fixed zone"):
        generate_force_sequence(*beam_mesh, MATERIALS["linear"], seed=1, steps=2,
                                recipe=dict(RECIPE, fixed_clearance=1.0))
    with pytest.raises(ValueError, match="noise"):
        generate_force_sequence(*beam_mesh, MATERIALS["linear"], seed=1, steps=2,
                                noise=np.nan, recipe=RECIPE)


def test_a_single_frame_is_no_release():
    """A let-go tool ends at zero force: with one frame that is the first, which has
    the unit force the sequence is scaled by (a zero there divided by zero)."""
    from liverreg.synthetic import force_trajectory

    released = 0
    for seed in range(40):
        one, meta = force_trajectory(np.random.default_rng(seed), 1, np.array([0, 0, 1.0]))
        many, meta_many = force_trajectory(np.random.default_rng(seed), 5, np.array([0, 0, 1.0]))
        assert np.linalg.norm(one[0]) == pytest.approx(1.0) and not meta["release"]
        released += meta_many["release"]
        assert np.allclose(one[0], many[0])  # the same draw otherwise
    assert released > 0
