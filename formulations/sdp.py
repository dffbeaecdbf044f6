"""Shor (semidefinite) relaxation of the reduced QCQP, in cvxpy with Clarabel.

The reduced problem (:mod:`formulations.reduced`) is ``min r^T Q r`` over
``r = (vec R_1, ..., vec R_N, 1)`` with ``R_k in SO(3)``. Lifting ``X = r r^T`` and
dropping ``rank X = 1`` gives the semidefinite program

    min tr(Q X)   s.t.  X >= 0 (PSD),  X_hh = 1,  and for every frame k:
        R_k^T R_k = I   (6 equations: columns orthonormal),
        R_k R_k^T = I   (6 redundant equations: rows orthonormal),
        c_a x c_b = c_c and  w_a x w_b = w_c for (a, b, c) cyclic
                        (9 + 9 equations on the columns c and rows w; quadratic = linear
                         in X through X_(., h), they encode det R_k = +1),

every one linear in X. Its optimum is a lower bound on F over ``SO(3)^N``, so
``F(candidate) - bound`` is a duality gap; when the solution has rank one (up to the
solver's accuracy), the relaxation is tight and its leading eigenvector gives the
global minimiser.

Size: X is ``(9N + 1)^2``; Clarabel's interior-point method works with a dense system
in the ``(9N+1)(9N+2)/2`` entries of X, which limits N: on the project's shared 2-core
machine N = 5 takes seconds, N = 8 about a minute and N = 10 about three minutes
(``benchmarks/bench_certificate.py``); N = 40 is out of reach. Larger problems are
bounded here by cutting them to their first N frames (:func:`first_frames`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from pm3opt.errors import InputError, SolverError
from pm3opt.problem import Problem

from .reduced import ReducedProblem, project_to_so3, reduced_problem, rotations_from_vector

__all__ = ["Constraints", "SDPBound", "dual_bound", "first_frames", "relaxation_constraints", "sdp_bound"]

FloatArray = NDArray[np.float64]

#: Relative eigenvalue threshold for the numerical rank of the SDP solution.
RANK_THRESHOLD = 1e-5


@dataclass(frozen=True, eq=False)
class SDPBound:
    """Outcome of :func:`sdp_bound`.

    Attributes
    ----------
    bound : float
        A rigorous lower bound on F from the solver's dual multipliers, corrected by the
        smallest eigenvalue of the dual slack (see :func:`sdp_bound`).
    primal : float
        ``tr(Q X*)`` at the solver's (approximately feasible) primal solution.
    status : str
        cvxpy's status.
    rank : int
        Numerical rank of ``X*``: eigenvalues above ``RANK_THRESHOLD`` times the largest.
    eigenvalues : ndarray, shape (9N + 1,)
        Of ``X*``, descending.
    rotations : ndarray, shape (N, 3, 3)
        Rotations rounded from the leading eigenvector (projected onto SO(3)).
    rounded_objective : float
        ``r^T Q r`` at those rotations (an upper bound on the minimum).
    n_frames : int
    seconds : float
        Set-up and solve.
    """

    bound: float
    primal: float
    status: str
    rank: int
    eigenvalues: FloatArray
    rotations: FloatArray
    rounded_objective: float
    n_frames: int
    seconds: float

    def gap(self, value: float) -> float:
        """Duality gap ``value - bound`` of a candidate objective."""
        return float(value - self.bound)


def _entry(k: int, row: int, col: int) -> int:
    """Index of ``R_k[row, col]`` in ``r`` (column-major ``vec``)."""
    return 9 * k + 3 * col + row


@dataclass(frozen=True, eq=False)
class Constraints:
    """The equalities ``tr(A_j X) = b_j`` of the relaxation, ``X`` of size ``9N + 1``.

    Each ``A_j = sum_t c_t sym(e_{i_t} e_{l_t}^T)`` is stored as its terms (``tr(A_j X) =
    sum_t c_t X[i_t, l_t]``). Order of the ``30N + 1`` constraints: orthonormal columns
    (6 per frame), orthonormal rows (6 per frame), column and row cross products (18 per
    frame, interleaved), and ``X_hh = 1`` last. Every rotation ``r`` satisfies
    ``r^T A_j r = b_j``.

    Attributes
    ----------
    size : int
        ``9N + 1``.
    term_constraint, term_row, term_col : ndarray of int, shape (terms,)
    term_coefficient : ndarray, shape (terms,)
    rhs : ndarray, shape (30N + 1,)
        ``b``.
    """

    size: int
    term_constraint: NDArray[np.int64]
    term_row: NDArray[np.int64]
    term_col: NDArray[np.int64]
    term_coefficient: NDArray[np.float64]
    rhs: NDArray[np.float64]

    @property
    def count(self) -> int:
        """Number of constraints, ``30N + 1``."""
        return int(self.rhs.shape[0])

    def combination(self, multipliers: NDArray[np.float64]) -> NDArray[np.float64]:
        """``sum_j y_j A_j``, dense, shape (9N + 1, 9N + 1)."""
        out = np.zeros((self.size, self.size))
        w = 0.5 * self.term_coefficient * np.asarray(multipliers)[self.term_constraint]
        np.add.at(out, (self.term_row, self.term_col), w)
        np.add.at(out, (self.term_col, self.term_row), w)
        return out

    def adjoint(self, matrix: NDArray[np.float64]) -> NDArray[np.float64]:
        """``(tr(A_j W))_j`` for a symmetric ``W``, shape (30N + 1,)."""
        w = self.term_coefficient * np.asarray(matrix)[self.term_row, self.term_col]
        return np.bincount(self.term_constraint, weights=w, minlength=self.count).astype(np.float64)

    def apply(self, vector: NDArray[np.float64]) -> NDArray[np.float64]:
        """``[A_1 r, ..., A_J r]``, shape (9N + 1, 30N + 1) (half the constraints' gradients)."""
        r = np.asarray(vector, dtype=float)
        out = np.zeros((self.size, self.count))
        w = 0.5 * self.term_coefficient
        np.add.at(out, (self.term_row, self.term_constraint), w * r[self.term_col])
        np.add.at(out, (self.term_col, self.term_constraint), w * r[self.term_row])
        return out

    def residuals(self, lifted: NDArray[np.float64]) -> NDArray[np.float64]:
        """``tr(A_j X) - b_j``, shape (30N + 1,)."""
        x = np.asarray(lifted, dtype=float)
        return self.adjoint(0.5 * (x + x.T)) - self.rhs

    def sparse(self) -> Any:
        """``A`` as a scipy sparse matrix of shape (30N + 1, (9N + 1)^2), acting on column-major ``vec X``."""
        from scipy.sparse import coo_matrix

        return coo_matrix(
            (self.term_coefficient, (self.term_constraint, self.term_col * self.size + self.term_row)),
            shape=(self.count, self.size**2),
        ).tocsr()


def relaxation_constraints(n_frames: int) -> Constraints:
    """The constraints of the relaxation for N frames (see :class:`Constraints`)."""
    entry = _entry
    h = 9 * n_frames
    terms: list[tuple[int, int, int, float]] = []  # (constraint, row, col, coefficient)
    rhs: list[float] = []

    def add(*items: tuple[int, int, float], value: float) -> None:
        j = len(rhs)
        terms.extend((j, i, l, c) for i, l, c in items)
        rhs.append(value)

    for rows in (False, True):  # columns c_a . c_b = delta_ab, then rows w_a . w_b = delta_ab
        for k in range(n_frames):  # set-up only; the solve is one SDP
            for a in range(3):
                for b in range(a, 3):
                    pairs = [(entry(k, a, t), entry(k, b, t)) if rows else (entry(k, t, a), entry(k, t, b))
                             for t in range(3)]  # fmt: skip
                    add(*((i, l, 1.0) for i, l in pairs), value=1.0 if a == b else 0.0)
    for k in range(n_frames):  # cross products, (a, b, c) cyclic: (u_a x u_b)_t = u_c[t] (encode det = +1)
        for a, b, c in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
            for t, (t1, t2) in enumerate(((1, 2), (2, 0), (0, 1))):
                # columns: R[t1,a] R[t2,b] - R[t2,a] R[t1,b] = R[t,c] h
                add((entry(k, t1, a), entry(k, t2, b), 1.0), (entry(k, t2, a), entry(k, t1, b), -1.0),
                    (entry(k, t, c), h, -1.0), value=0.0)  # fmt: skip
                # rows: R[a,t1] R[b,t2] - R[a,t2] R[b,t1] = R[c,t] h
                add((entry(k, a, t1), entry(k, b, t2), 1.0), (entry(k, a, t2), entry(k, b, t1), -1.0),
                    (entry(k, c, t), h, -1.0), value=0.0)  # fmt: skip
    add((h, h, 1.0), value=1.0)
    table = np.array(terms, dtype=float)
    return Constraints(
        size=h + 1,
        term_constraint=table[:, 0].astype(np.int64),
        term_row=table[:, 1].astype(np.int64),
        term_col=table[:, 2].astype(np.int64),
        term_coefficient=table[:, 3].copy(),
        rhs=np.array(rhs),
    )


def dual_bound(
    matrix: NDArray[np.float64], constraints: Constraints, multipliers: NDArray[np.float64]
) -> tuple[float, float]:
    """A valid lower bound on ``min r^T Q r`` over ``SO(3)^N`` from any multipliers ``y``.

    For every feasible ``r`` (``|r|^2 = 3N + 1``), ``r^T Q r = r^T S(y) r + b^T y`` with
    ``S(y) = Q - sum_j y_j A_j``, so the minimum is at least
    ``b^T y + (3N + 1) min(0, lambda_min(S(y)))``.

    Returns
    -------
    bound : float
    lambda_min : float
        Of ``S(y)``.
    """
    y = np.asarray(multipliers, dtype=float)
    slack = matrix - constraints.combination(y)
    lam_min = float(np.linalg.eigvalsh(slack)[0])
    n_frames = (constraints.size - 1) // 9
    return float(constraints.rhs @ y + (3 * n_frames + 1) * min(0.0, lam_min)), lam_min


def first_frames(problem: Problem, n_frames: int) -> Problem:
    """The same problem restricted to its first ``n_frames`` frames (weights kept)."""
    if not 1 <= n_frames <= problem.n_frames:
        raise InputError(f"n_frames must be between 1 and {problem.n_frames}, got {n_frames}")
    k = slice(0, n_frames)
    return replace(
        problem,
        sources_mm=problem.sources_mm[k],
        directions=problem.directions[k],
        mask=problem.mask[k],
        time_s=problem.time_s[k],
        frame=problem.frame[k],
        gantry_deg=problem.gantry_deg[k],
        kv_source_deg=problem.kv_source_deg[k],
        pixels=None if problem.pixels is None else problem.pixels[k],
        data_weights=problem.data_weights[k],
        interval_weights=problem.interval_weights[: max(n_frames - 1, 0)],
    )


def sdp_bound(problem: Problem | ReducedProblem, *, solver_options: dict[str, float] | None = None) -> SDPBound:
    """Solve the Shor relaxation with redundant constraints; see the module docstring.

    Parameters
    ----------
    problem : Problem or ReducedProblem
    solver_options : dict, optional
        Passed to Clarabel (for example ``tol_gap_rel``).

    Returns
    -------
    SDPBound
    """
    import cvxpy as cp

    start = time.perf_counter()
    reduced = problem if isinstance(problem, ReducedProblem) else reduced_problem(problem)
    q = reduced.matrix
    n_frames = reduced.n_frames
    m = q.shape[0]
    h = m - 1
    # On the feasible set tr((Lambda_k kron I_3) X_kk) = tr(Lambda_k) and X_hh = 1, so moving
    # the part of Q of that form into a constant changes no feasible value; it removes the
    # large, nearly cancelling terms (the rigid term's w_r sum |R_k x_i|^2) from the SDP's
    # objective, whose tolerances are relative. Lambda_k is the least-squares fit of the
    # diagonal blocks; the remainder is scaled to entries of order one.
    idx = np.arange(9 * n_frames).reshape(n_frames, 3, 3)  # [k, column a, row t]
    diag_blocks = q[idx[:, :, None, :, None], idx[:, None, :, None, :]]  # (N, a, b, t, u)
    fit = np.einsum("kabtt->kab", diag_blocks) / 3.0  # Lambda_k
    offset = np.zeros_like(q)
    offset[idx.reshape(n_frames, 9)[:, :, None], idx.reshape(n_frames, 9)[:, None, :]] = np.kron(fit, np.eye(3))
    offset[h, h] = q[h, h]
    constant = float(np.einsum("kaa->", fit) + q[h, h])
    rest = q - offset
    scale = float(np.abs(rest).max()) or 1.0
    cons = relaxation_constraints(n_frames)
    x = cp.Variable((m, m), symmetric=True)
    equalities = cons.sparse() @ cp.vec(x, order="F") == cons.rhs
    program = cp.Problem(cp.Minimize(cp.trace((rest / scale) @ x)), [x >> 0, equalities])
    try:
        program.solve(solver=cp.CLARABEL, **(solver_options or {}))
    except cp.error.SolverError as exc:
        raise SolverError(f"SDP relaxation: Clarabel failed ({exc})") from None
    if x.value is None:
        raise SolverError(f"SDP relaxation: no solution (status {program.status})")
    xv = 0.5 * (x.value + x.value.T)
    eigenvalues, vectors = np.linalg.eigh(xv)
    eigenvalues, vectors = eigenvalues[::-1], vectors[:, ::-1]
    rank = int(np.sum(eigenvalues > RANK_THRESHOLD * eigenvalues[0]))
    lead = vectors[:, 0] * np.sqrt(max(eigenvalues[0], 0.0))
    lead = lead / lead[h] if lead[h] != 0 else lead
    rotations = project_to_so3(rotations_from_vector(lead))
    # A rigorous bound from the dual multipliers, whatever the solver's accuracy
    # (:func:`dual_bound`, on the shifted and scaled objective). cvxpy's sign convention
    # for the equality duals is tried both ways; each gives a valid bound, the larger is kept.
    duals = np.asarray(equalities.dual_value, dtype=float)
    bound = max(constant + scale * dual_bound(rest / scale, cons, sign * duals)[0] for sign in (1.0, -1.0))
    return SDPBound(
        bound=bound,
        primal=constant + scale * float(program.value),
        status=str(program.status),
        rank=rank,
        eigenvalues=eigenvalues,
        rotations=rotations,
        rounded_objective=reduced.value(rotations),
        n_frames=n_frames,
        seconds=time.perf_counter() - start,
    )
