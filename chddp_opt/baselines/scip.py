"""Solve a Drake ``MathematicalProgram`` with SCIP (pyscipopt): the licence-free MIQP path (SPEC 6).

Drake 1.51 has no SCIP interface, so :func:`to_scip` translates the program into a SCIP model:

* decision variables keep their order; continuous / binary / integer types; bounds from every
  ``BoundingBoxConstraint`` (intersected; SCIP's default lower bound 0 is never used);
* ``LinearConstraint`` / ``LinearEqualityConstraint``: one SCIP row per finite row of ``A x``;
* ``LorentzConeConstraint`` ``z = A x + b, z_0 >= |z_1..|``: ``sqrt(sum z_i^2) <= z_0``, a convex
  nonlinear row SCIP recognises as a second-order cone;
* ``RotatedLorentzConeConstraint`` ``z_0 z_1 >= |z_2..|^2, z_0, z_1 >= 0``: the equivalent cone
  ``sqrt((z_0 - z_1)^2 + 4 |z_2..|^2) <= z_0 + z_1``, or, when one side is a positive constant
  (an epigraph ``s >= |r|^2``), the convex quadratic row ``|z_2..|^2 <= z_c z_other``, which
  SCIP's quadratic handling separates better than a general cone;
* ``QuadraticConstraint`` ``lb <= 0.5 x'Qx + b'x <= ub``: a quadratic row;
* ``LinearCost`` ``a'x + c``: added to SCIP's (linear) objective; ``QuadraticCost``
  ``0.5 x'Qx + b'x + c``: one epigraph variable ``s >= 0.5 x'Qx + b'x`` per cost, so that SCIP
  separates every cost term by itself (one epigraph per knot gives tighter outer approximations
  than one for the sum).

Anything else (generic, PSD, exponential-cone constraints, L2-norm or generic costs) raises
``ValueError`` naming the type, so a program is never solved with a part silently dropped.
:func:`solve_with_scip` returns a :class:`ScipSolution`: incumbent, proven bound, gap, nodes, time.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import pyscipopt as ps
from pydrake.solvers import MathematicalProgram
from pydrake.symbolic import Variable

__all__ = ["ScipSolution", "to_scip", "solve_with_scip", "SCIP_VERSION"]

SCIP_VERSION = getattr(ps, "__version__", "?")

_UNSUPPORTED = ("generic_constraints", "positive_semidefinite_constraints",
                "linear_matrix_inequality_constraints", "exponential_cone_constraints",
                "linear_complementarity_constraints", "generic_costs", "l2norm_costs")

# SCIP status -> the names used in results (both the solver-neutral "optimal"/"time_limit" and
# SCIP's own are kept: status is ours, scip_status SCIP's)
_STATUS = {"optimal": "optimal", "gaplimit": "gap_limit", "timelimit": "time_limit",
           "infeasible": "infeasible", "unbounded": "unbounded", "inforunbd": "infeasible_or_unbounded",
           "nodelimit": "node_limit", "userinterrupt": "interrupted", "sollimit": "solution_limit",
           "memlimit": "memory_limit"}


@dataclass(frozen=True)
class ScipSolution:
    """What SCIP returned for a program with N decision variables.

    status: ``optimal``, ``gap_limit``, ``time_limit``, ``infeasible``, ... (SCIP's status mapped,
    see ``_STATUS``); x: (N,) incumbent in ``prog.decision_variables()`` order, or None when no
    feasible point was found; objective: incumbent value (inf without one); bound: proven lower
    bound (-inf when none); gap: SCIP's relative gap |objective - bound| / min(|objective|, |bound|)
    (inf without an incumbent); nodes: branch-and-bound nodes; seconds: SCIP's solving time;
    first_solution_seconds: time of the first incumbent (None without one); root_bound: the
    bound after the root node (how tight the formulation's relaxation is).
    """

    status: str
    x: np.ndarray | None
    objective: float
    bound: float
    gap: float
    nodes: int
    seconds: float
    first_solution_seconds: float | None = None
    root_bound: float = -math.inf
    scip_status: str = ""

    @property
    def has_solution(self) -> bool:
        return self.x is not None

    def value(self, prog: MathematicalProgram, variables) -> np.ndarray:
        """Values of Drake variables (any shape) in the incumbent, same shape."""
        if self.x is None:
            raise ValueError("no incumbent: SCIP found no feasible point")
        arr = np.asarray(variables, dtype=object)
        idx = np.asarray(prog.FindDecisionVariableIndices(arr.ravel().tolist()), int)
        return self.x[idx].reshape(arr.shape)


def _indices(prog: MathematicalProgram, variables) -> np.ndarray:
    return np.asarray(prog.FindDecisionVariableIndices(list(variables)), int)


def _affine(A, b, cols: np.ndarray, xs: list) -> list:
    """Rows of A x + b (A sparse (k, len(cols))) as SCIP expressions."""
    A = A.tocsr() if hasattr(A, "tocsr") else np.asarray(A)
    out = []
    for i in range(A.shape[0]):
        if hasattr(A, "tocsr"):
            lo, hi = A.indptr[i], A.indptr[i + 1]
            terms = [(A.data[p], xs[cols[A.indices[p]]]) for p in range(lo, hi) if A.data[p] != 0.0]
        else:
            terms = [(A[i, c], xs[cols[c]]) for c in range(A.shape[1]) if A[i, c] != 0.0]
        out.append(ps.quicksum(a * v for a, v in terms) + float(b[i]))
    return out


def _quadratic(Q: np.ndarray, bvec: np.ndarray, cols: np.ndarray, xs: list):
    """0.5 x'Qx + b'x as a SCIP expression (Q symmetric (k, k), only upper triangle used)."""
    Q = np.asarray(Q, float)
    expr = ps.quicksum(float(bvec[i]) * xs[cols[i]] for i in range(len(cols)) if bvec[i] != 0.0)
    for i in range(len(cols)):
        if Q[i, i] != 0.0:
            expr += 0.5 * float(Q[i, i]) * xs[cols[i]] * xs[cols[i]]
        for j in range(i + 1, len(cols)):
            q = 0.5 * (Q[i, j] + Q[j, i])
            if q != 0.0:
                expr += float(q) * xs[cols[i]] * xs[cols[j]]
    return expr


def to_scip(prog: MathematicalProgram, name: str = "drake") -> tuple[ps.Model, list]:
    """Translate ``prog`` into a SCIP model.

    Returns (model, variables): ``variables[i]`` is the SCIP variable of
    ``prog.decision_variables()[i]``; SCIP's objective (constant cost terms in its objective
    offset, so that its gaps are the program's) equals the program's. Raises ValueError on a
    constraint or cost type the translator does not handle.
    """
    for kind in _UNSUPPORTED:
        if len(getattr(prog, kind)()):
            raise ValueError(f"scip translator: {kind} are not supported ({len(getattr(prog, kind)())} in the program)")
    n = prog.num_vars()
    lo, hi = np.full(n, -np.inf), np.full(n, np.inf)
    for bb in prog.bounding_box_constraints():
        cols = _indices(prog, bb.variables())
        ev = bb.evaluator()
        # a variable may appear twice in one binding: intersect entry by entry
        for c, l, u in zip(cols, ev.lower_bound(), ev.upper_bound()):
            lo[c], hi[c] = max(lo[c], l), min(hi[c], u)
    model = ps.Model(name)
    xs = []
    for i, v in enumerate(prog.decision_variables()):
        t = v.get_type()
        if t == Variable.Type.BINARY:
            vt, l, u = "B", max(lo[i], 0.0), min(hi[i], 1.0)
        elif t == Variable.Type.INTEGER:
            vt, l, u = "I", lo[i], hi[i]
        elif t == Variable.Type.CONTINUOUS:
            vt, l, u = "C", lo[i], hi[i]
        else:
            raise ValueError(f"scip translator: variable {v.get_name()} has unsupported type {t}")
        if l > u:
            l = u = 0.5 * (l + u)  # crossing bounds: SCIP would reject; keep it detectably infeasible
            model.addCons(ps.quicksum([]) >= 1.0, name=f"crossed_bounds_{i}")
        xs.append(model.addVar(name=f"v{i}", vtype=vt, lb=None if l == -np.inf else float(l),
                               ub=None if u == np.inf else float(u)))

    for kind in ("linear_constraints", "linear_equality_constraints"):
        for k, c in enumerate(getattr(prog, kind)()):
            ev = c.evaluator()
            cols = _indices(prog, c.variables())
            rows = _affine(ev.get_sparse_A(), np.zeros(ev.num_constraints()), cols, xs)
            for r, (expr, l, u) in enumerate(zip(rows, ev.lower_bound(), ev.upper_bound())):
                if l == u:
                    model.addCons(expr == float(l), name=f"{kind[:6]}{k}_{r}")
                else:
                    if np.isfinite(l):
                        model.addCons(expr >= float(l), name=f"{kind[:6]}{k}_{r}_lo")
                    if np.isfinite(u):
                        model.addCons(expr <= float(u), name=f"{kind[:6]}{k}_{r}_hi")
    for k, c in enumerate(prog.lorentz_cone_constraints()):
        ev = c.evaluator()
        z = _affine(ev.A(), ev.b(), _indices(prog, c.variables()), xs)
        model.addCons(ps.sqrt(ps.quicksum(zi * zi for zi in z[1:])) <= z[0], name=f"soc{k}")
    for k, c in enumerate(prog.rotated_lorentz_cone_constraints()):
        ev = c.evaluator()
        z = _affine(ev.A(), ev.b(), _indices(prog, c.variables()), xs)
        A = ev.A().tocsr()
        const = [i for i in (0, 1) if A.indptr[i + 1] == A.indptr[i]]  # a side with no variables
        if const and ev.b()[const[0]] > 0:
            # z_0 z_1 >= |z_2..|^2 with z_c > 0 constant: the convex quadratic |z_2..|^2 <= z_c z_other
            c, o = const[0], 1 - const[0]
            model.addCons(ps.quicksum(zi * zi for zi in z[2:]) <= float(ev.b()[c]) * z[o], name=f"rsoc{k}")
            continue
        model.addCons(z[0] >= 0.0, name=f"rsoc{k}_z0")
        model.addCons(z[1] >= 0.0, name=f"rsoc{k}_z1")
        model.addCons(ps.sqrt((z[0] - z[1]) * (z[0] - z[1]) + ps.quicksum(4.0 * zi * zi for zi in z[2:]))
                      <= z[0] + z[1], name=f"rsoc{k}")
    for k, c in enumerate(prog.quadratic_constraints()):
        ev = c.evaluator()
        expr = _quadratic(ev.Q(), ev.b(), _indices(prog, c.variables()), xs)
        l, u = float(ev.lower_bound()[0]), float(ev.upper_bound()[0])
        if np.isfinite(l):
            model.addCons(expr >= l, name=f"quad{k}_lo")
        if np.isfinite(u):
            model.addCons(expr <= u, name=f"quad{k}_hi")

    objective, constant = ps.quicksum([]), 0.0
    for c in prog.linear_costs():
        ev = c.evaluator()
        cols = _indices(prog, c.variables())
        objective += ps.quicksum(float(a) * xs[cols[i]] for i, a in enumerate(ev.a()) if a != 0.0)
        constant += float(ev.b())
    for k, c in enumerate(prog.quadratic_costs()):
        ev = c.evaluator()
        cols = _indices(prog, c.variables())
        epi = model.addVar(name=f"cost{k}", lb=None)
        model.addCons(_quadratic(ev.Q(), ev.b(), cols, xs) <= epi, name=f"cost{k}")
        objective += epi
        constant += float(ev.c())
    model.setObjective(objective + constant, "minimize")  # the constant becomes SCIP's offset
    return model, xs


def solve_with_scip(prog: MathematicalProgram, *, time_limit: float | None = None, gap: float | None = None,
                    seed: int = 0, verbose: bool = False, params: dict | None = None) -> ScipSolution:
    """Translate and solve ``prog`` with SCIP (single thread).

    time_limit: seconds (None: none); gap: stop at this relative gap (None: SCIP's default, 0);
    seed: SCIP's random seed shift (reproducible runs); params: extra SCIP parameters by name.
    An initial guess set on the program (``prog.SetInitialGuess``) is handed to SCIP as a partial
    solution, which SCIP completes (it may reject it). Returns a :class:`ScipSolution`; the
    objective, bound and gap include the program's constant cost terms.
    """
    model, xs = to_scip(prog)
    if not verbose:
        model.hideOutput()
    if time_limit is not None:
        model.setParam("limits/time", max(float(time_limit), 0.01))
    if gap is not None:
        model.setParam("limits/gap", float(gap))
    model.setParam("randomization/randomseedshift", int(seed))
    for k, v in (params or {}).items():
        model.setParam(k, v)
    guess = prog.GetInitialGuess(prog.decision_variables())
    if np.any(np.isfinite(guess)):
        sol = model.createPartialSol()
        for v, g in zip(xs, guess):
            if np.isfinite(g):
                model.setSolVal(sol, v, float(g))
        model.addSol(sol)
    t0 = time.perf_counter()
    model.optimize()
    wall = time.perf_counter() - t0
    status = model.getStatus()
    has = model.getNSols() > 0
    x = None
    first = None
    objective, bound = math.inf, -math.inf
    if has:
        best = model.getBestSol()
        x = np.array([model.getSolVal(best, v) for v in xs])
        objective = model.getSolObjVal(best)
        first = float(min(model.getSolTime(s) for s in model.getSols()))
    try:
        bound = model.getDualbound()
    except Exception:  # noqa: BLE001 -- SCIP has no bound before the root is solved
        bound = -math.inf
    try:
        root = model.getDualboundRoot()
    except Exception:  # noqa: BLE001
        root = -math.inf
    if status == "infeasible":
        bound = math.inf
    if has and math.isfinite(bound):
        denom = min(abs(objective), abs(bound))
        g = abs(objective - bound) / denom if denom > 0 else (0.0 if objective == bound else math.inf)
    else:
        g = math.inf
    seconds = float(model.getSolvingTime()) if model.getStage() >= 3 else wall
    nodes = int(model.getNNodes())
    model.freeProb()
    return ScipSolution(status=_STATUS.get(status, status), x=x, objective=float(objective), bound=float(bound),
                        gap=float(g), nodes=nodes, seconds=seconds, first_solution_seconds=first,
                        root_bound=float(root), scip_status=status)
