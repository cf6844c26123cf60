"""Speed and accuracy of MLDC step 1 (lenscal.methods.correction.correct_points, paper eq. 12).

Prints:
1. per-view time of ``correct_points`` on the 15 training views (28x40 corners) of
   ``simulate("hard", sigma, rng=123)`` for sigma 0, 0.5 and 1.0: wall and CPU (process) time,
   mean and max, LM iterations, CG iterations, direct factorisations, corner motion, views
   stopped by ``max_move``; for
   - the default: CG on the Jacobian itself (matrix-free LM hook) and the ``max_move="auto"`` stop;
   - ``max_move=None``: the same solver, the LM allowed to run to a zero (or ``max_iter``);
   - ``matrix_free=False, max_move=None``: CG on the assembled ``J^T J``, the previous default;
   - ``linear_solver="banded", max_move=None``: the direct solver alone;
   with the largest difference of the corrected corners against the previous default;
2. one normal-equation solve: CG, the banded-arrow direct solver and the LM's generic
   ``solve_normal`` (SuperLU, minimum-degree ordering);
3. the field error (``lenscal.evaluation.metrics.field_error``, RMS px) of ``mldc`` with the default
   ``max_move="auto"`` and with ``max_move=None`` on ``simulate("hard", sigma, rng=seed)``, sigma 0,
   0.5, 1 and seeds 0, 1, 2 (``--seeds`` for more), and the CPU time of ``mldc``.

Wall times depend on what else runs on the machine; CPU time is the fairer number on a shared
one. ``correct_points`` limits BLAS to one thread (with threadpoolctl installed); the single
solve below is timed the same way.
Run: ``python benchmarks/bench_correction.py`` (1-2 minutes; ``--no-methods`` skips 3).
"""
from __future__ import annotations

import argparse
import contextlib
import time

import numpy as np
import scipy.sparse as sp

from lenscal._runtime import single_thread_blas
from lenscal.methods import correction, mldc
from lenscal.methods.correction import correct_points, correction_problem
from lenscal.evaluation import field_error
from lenscal.estimation.lm import solve_normal
from lenscal.evaluation.synthetic import simulate


def bench_views(sim, **kw):
    board = sim.train.board
    correct_points(sim.train.views[0].corners, board, **kw)  # warm-up (imports, BLAS threads)
    wall, cpu, rows, q = [], [], [], []
    for v in sim.train.views:
        t, c = time.perf_counter(), time.process_time()
        res = correct_points(v.corners, board, **kw)
        wall.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
        rows.append((res.iterations, res.cg_iterations, res.factorisations, res.moved_rms, res.success,
                     res.status == "max_move"))
        q.append(res.q_corrected)
    its, cg, fac, moved, ok, stop = (np.array(a) for a in zip(*rows))
    return dict(wall=np.array(wall), cpu=np.array(cpu), its=its, cg=cg, fac=fac, moved=moved,
                ok=int(ok.sum()), stopped=int(stop.sum()), q=q)


@contextlib.contextmanager
def correct_points_options(**kw):
    """``mldc`` with other ``correct_points`` options (it looks the function up at every call)."""
    orig = correction.correct_points
    correction.correct_points = lambda q, board, **k: orig(q, board, **{**k, **kw})
    try:
        yield
    finally:
        correction.correct_points = orig


def _one_blas_thread():
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        import contextlib
        return contextlib.nullcontext()
    return threadpool_limits(1, user_api="blas")


def bench_solve(sim, reps=5, damping=1.0):
    p = correction_problem(sim.train.views[0].corners, sim.train.board, linear_solver="pcg")
    r, J = p.residual(p.x0, True)
    A = (J.T @ J).tocsc()
    A = (A + sp.diags(damping * A.diagonal())).tocsc()  # the LM's first system (lambda0 = 1)
    b = -(J.T @ r)
    out = {}
    with _one_blas_thread():  # as correct_points runs it
        for name, f in (("block-preconditioned CG", p.solver), ("banded-arrow direct", p.solver.direct),
                        ("solve_normal (SuperLU, MMD)", solve_normal)):
            f(A, b)
            ts = []
            for _ in range(reps):
                c = time.process_time()
                x = f(A, b)
                ts.append(time.process_time() - c)
            out[name] = (min(ts), float(np.linalg.norm(A @ x - b) / np.linalg.norm(b)))
    return out, p.solver.direct.n, p.solver.direct.kd


CONFIGS = (("default", {}),
           ("max_move=None", dict(max_move=None)),
           ("assembled (old)", dict(matrix_free=False, max_move=None)),
           ("banded direct", dict(linear_solver="banded", max_move=None)))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--no-methods", action="store_true", help="skip the mldc field errors")
    ap.add_argument("--seeds", type=int, default=3, help="seeds 0..N-1 for the field errors (default 3)")
    args = ap.parse_args(argv)

    print("correct_points per view, simulate('hard', sigma, rng=123): 15 views x 1120 corners, "
          "offsets, lambda0=1")
    print(f"{'sigma':>5s} {'setting':15s} {'wall mean':>9s} {'wall max':>8s} {'cpu mean':>8s} "
          f"{'cpu max':>7s} {'iter':>5s} {'iter max':>8s} {'CG it/LM it':>11s} {'factor':>6s} {'moved px':>8s} "
          f"{'ok':>5s} {'stopped':>7s} {'max |dq| px':>11s}")
    cpu_means = {}
    for sigma in (0.0, 0.5, 1.0):
        sim = simulate("hard", sigma, rng=123)
        runs = {label: bench_views(sim, **kw) for label, kw in CONFIGS}
        for label, _ in CONFIGS:
            s = runs[label]
            cpu_means.setdefault(label, []).append(s["cpu"].mean())
            dq = max(float(np.nanmax(np.abs(a - b))) for a, b in zip(runs["assembled (old)"]["q"], s["q"]))
            print(f"{sigma:5.1f} {label:15s} "
                  f"{1e3 * s['wall'].mean():7.0f}ms {1e3 * s['wall'].max():6.0f}ms {1e3 * s['cpu'].mean():6.0f}ms "
                  f"{1e3 * s['cpu'].max():5.0f}ms {s['its'].mean():5.1f} {s['its'].max():8d} "
                  f"{s['cg'].sum() / max(s['its'].sum(), 1):11.1f} {s['fac'].mean():6.1f} {s['moved'].mean():8.2f} "
                  f"{s['ok']:>3d}/15 {s['stopped']:7d} {dq:11.1e}")
    for label, v in cpu_means.items():
        print(f"mean CPU per view over sigma 0, 0.5, 1 ({label}): {1e3 * np.mean(v):.0f} ms")
    sim = simulate("hard", 0.1, rng=0)
    s = bench_views(sim, parametrisation="points", lambda0=1e-4)
    print(f"points, lambda0=1e-4 (literal), sigma 0.1 rng=0, banded direct: cpu mean {1e3 * s['cpu'].mean():.0f} ms, "
          f"{s['its'].mean():.1f} iterations, moved {s['moved'].mean():.2f} px, ok {s['ok']}/15")

    solves, n, kd = bench_solve(sim)
    print(f"\none normal-equation solve, lambda=1 ({n} unknowns, band half-width {kd} + border), CPU time:")
    for name, (t, rel) in solves.items():
        print(f"  {name:30s} {1e3 * t:7.1f} ms   relative residual {rel:.1e}")

    if args.no_methods:
        return 0
    print("\nmldc: field error (RMS px over the image, best homography removed) and CPU s of the whole fit:")
    print(f"{'sigma':>5s} {'seed':>4s} {'auto':>8s} {'None':>8s} {'cpu s':>6s} {'cpu s':>6s}  (max_move)")
    tot = {"auto": [], None: []}
    for sigma in (0.0, 0.5, 1.0):
        for seed in range(args.seeds):
            s = simulate("hard", sigma, rng=seed)
            row = []
            for mm in ("auto", None):
                with correct_points_options(max_move=mm), single_thread_blas():
                    c0 = time.process_time()
                    c = mldc(s.train)
                    t = time.process_time() - c0
                fe = field_error(c.distortion, s.camera.distortion, s.camera.image_size)["rms"]
                row.append((fe, t))
                tot[mm].append(fe)
            print(f"{sigma:5.1f} {seed:4d} {row[0][0]:8.3f} {row[1][0]:8.3f} {row[0][1]:6.2f} {row[1][1]:6.2f}")
    print(f"mean field error: max_move='auto' {np.mean(tot['auto']):.3f} px, max_move=None {np.mean(tot[None]):.3f} px")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
