"""design.observer_form: the dead-reckoned rows integrate the measured velocity.

Known answers on the stored gains (scaffolding and the real design): the rate of no_y's
dead-reckoned y is the model's ``y' = v`` of the *measured* velocity channel (u, v, w are
ENU world velocities), whatever the estimate z holds; its residuals and feedback rows are those
of the reduced design.
"""

from __future__ import annotations

import numpy as np
import pytest

from _fixture_gains import any_gains, design_gains, fixture_gains  # noqa: F401  (fixtures)
from design.conventions import STATE_INDEX
from design.measurements import output_matrix
from design.observer_form import measured_average, vertex_matrices


def test_measured_average_known_answer():
    # channels: x, psi, psi (two yaw sources), on states (x, psi, r)
    Cs = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 1.0, 0.0]])
    Pi, M = measured_average(Cs)
    np.testing.assert_array_equal(Pi, [1.0, 1.0, 0.0])
    np.testing.assert_array_equal(M, [[1.0, 0.0, 0.0], [0.0, 0.5, 0.5], [0.0, 0.0, 0.0]])


@pytest.mark.parametrize("name", ["no_x", "no_y"])
def test_dead_reckoned_position_integrates_measured_velocity(any_gains, name):
    g = any_gains
    o = next(o for o in g.observers if o.name == name)
    d = STATE_INDEX[name[3:]]
    assert o.dead_reckoned_states == (name[3:],)
    rng = np.random.default_rng(3)
    vel = [o.channels.index(c) for c in ("u", "v", "w")]
    for i in range(len(g.vertices_rad)):
        A = np.asarray(g.A[i])
        for _ in range(3):
            z = rng.normal(0.0, 1.0, 12)                  # any estimate state
            y = rng.normal(0.0, 1.0, len(o.channels))
            rate = o.N[i][d] @ z + o.L[i][d] @ y          # du = 0
            want = A[d, [STATE_INDEX[s] for s in ("u", "v", "w")]] @ y[vel]
            assert rate == pytest.approx(want, abs=1e-12)
        # the model's kinematics (u, v, w are ENU world velocities): x' = u, y' = v
        want_row = np.zeros(3)
        want_row[d] = 1.0
        np.testing.assert_array_equal(A[d, [STATE_INDEX[s] for s in ("u", "v", "w")]],
                                      want_row)


def test_feedback_rows_are_the_reduced_design(fixture_gains):
    """S rows: N_S = T1 A_SS - K C_S, L_S = K + N_S T2, G_S = T1 B_S, as before."""
    g = fixture_gains
    o = next(o for o in g.observers if o.name == "no_y")
    S = [STATE_INDEX[s] for s in o.lyapunov_states]
    D = [STATE_INDEX[s] for s in o.dead_reckoned_states]
    Cs = output_matrix(o.channels)[:, S]
    T = np.linalg.pinv(np.vstack([np.eye(len(S)), Cs]))
    T1, T2 = T[:, :len(S)], T[:, len(S):]
    A, B = np.asarray(g.A[0]), np.asarray(g.B[0])
    K = o.K[0][S]
    N, G, L = vertex_matrices(A, B, S, D, Cs, T1, T2, K)
    Ns = T1 @ A[np.ix_(S, S)] - K @ Cs
    np.testing.assert_allclose(N[np.ix_(S, S)], Ns, atol=1e-12)
    np.testing.assert_allclose(L[S], K + Ns @ T2, atol=1e-12)
    np.testing.assert_allclose(G[S], T1 @ B[S], atol=1e-12)
    np.testing.assert_allclose(G[D], B[D], atol=0)
    assert np.abs(N[:, D]).max() == 0.0                 # nothing depends on the dead state
