"""The fused CPU kernel: the host step against the jitted one, the host block against the XLA block, caching."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numba
import numpy as np
import pytest
from conftest import TINY_GRID_KW, random_tables

from gpi_jax import Grid, SolverSettings, build_model, solve_model
from gpi_jax.bellman import evaluate_step, improve_step, q_values_step
from gpi_jax.fused import FusedEvaluateProgram, FusedProgram, FusedStep, _dynamic, _together
from gpi_jax.fused_kernels import kernels
from gpi_jax.fused_sync import atomic_add, atomic_load, relax
from gpi_jax.sweeps import _improve_chunk


def test_host_step_is_the_jitted_step(tiny_model):
    # The solver's host loop and improve_step's callback run the same kernel; only the continuation
    # is computed apart (numpy there, XLA here, which may fuse its multiply-add): 1 ulp at most.
    X, Y, H = tiny_model.state_cost.shape
    v_next = np.random.default_rng(3).uniform(0, 50, (X, Y, H)).astype(np.float32)
    step = FusedStep(tiny_model)
    for k in range(3):
        want_v, want_p = jax.jit(improve_step, static_argnames="kernel")(tiny_model, jnp.asarray(v_next),
                                                                         jnp.int32(k), kernel="fused")
        got_v, got_p = step(v_next, k)
        np.testing.assert_array_max_ulp(got_v, np.asarray(want_v), maxulp=1)
        np.testing.assert_array_equal(got_p, want_p)


@pytest.mark.parametrize("gauss_seidel", [True, False])
@pytest.mark.parametrize("n, write", [(4, True), (1, False), (3, False)])
def test_host_block_follows_the_compiled_block(tiny_model, gauss_seidel, n, write):
    # Same steps, same reading rule (Gauss-Seidel reads what it just wrote), same writes and change.
    T = tiny_model.occupancy.shape[0]
    value, policy, src = random_tables(tiny_model, 5, with_src=not gauss_seidel)
    args = (jnp.int32(T - 1), jnp.int32(n), jnp.bool_(write))
    src_j = None if src is None else jnp.asarray(src)
    want = _improve_chunk(tiny_model, jnp.asarray(value), jnp.asarray(policy), src_j, *args, length=4,
                          gauss_seidel=gauss_seidel, kernel="windows", mesh=None, batch=1)
    got = FusedProgram(tiny_model, length=4, gauss_seidel=gauss_seidel)(tiny_model, value.copy(), policy.copy(),
                                                                         src, *args)
    np.testing.assert_allclose(got[0], want[0], rtol=1e-6, atol=1e-4)
    np.testing.assert_array_equal(got[1], want[1])
    np.testing.assert_allclose(got[2], want[2], rtol=1e-5, atol=1e-4)
    if not write:
        np.testing.assert_array_equal(got[0], value)  # the seam check writes no value


@pytest.mark.parametrize("gauss_seidel", [True, False])
def test_programs_compile_everything_before_the_passes(tiny_model, gauss_seidel):
    # Compiling counts as the solve's compile time only if a pass finds every kernel compiled for
    # its argument types (a read-only array is another numba type: a second compile mid-pass).
    T = tiny_model.occupancy.shape[0]
    shape = (T, *tiny_model.state_cost.shape)
    improve = FusedProgram(tiny_model, length=4, gauss_seidel=gauss_seidel)
    evaluate = FusedEvaluateProgram(improve.step, length=4, gauss_seidel=gauss_seidel)
    ns = kernels(*tiny_model.widths[:2])
    dispatchers = [ns.block, ns.kernel, ns.evaluate, ns.continuation]
    before = [len(d.signatures) for d in dispatchers]
    value, policy = np.zeros(shape, np.float32), np.zeros(shape, np.int32)
    src = None if gauss_seidel else jnp.zeros(shape)  # the solver's synchronous source may be a JAX array
    for n, write in ((4, True), (1, False)):
        value, policy, _ = improve(tiny_model, value, policy, src, jnp.int32(T - 1), jnp.int32(n), np.bool_(write))
    evaluate(tiny_model, value, policy, src, jnp.int32(T - 1))
    assert [len(d.signatures) for d in dispatchers] == before


def test_chained_block_is_its_steps_one_by_one(tiny_model):
    # In a chained block each step's kernel writes the next step's continuation from its new values;
    # it must round as the continuation pass does, so block boundaries do not change the table.
    T = tiny_model.occupancy.shape[0]
    table = np.random.default_rng(2).uniform(0, 50, (T, *tiny_model.state_cost.shape)).astype(np.float32)
    step = FusedStep(tiny_model)
    a, b = table.copy(), table.copy()
    pa, pb = np.zeros(table.shape, np.int32), np.zeros(table.shape, np.int32)
    change = step.block(a, pa, a, T - 1, T, chain=True, write=True)
    singles = [step.block(b, pb, b, k, 1, chain=True, write=True)[0] for k in range(T - 1, -1, -1)]
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(pa, pb)
    np.testing.assert_array_equal(change, np.stack(singles))


@pytest.mark.parametrize("threads", [1, 3])
def test_the_table_does_not_depend_on_the_thread_count(tiny_model, monkeypatch, threads):
    import numba

    T = tiny_model.occupancy.shape[0]
    table = np.random.default_rng(4).uniform(0, 50, (T, *tiny_model.state_cost.shape)).astype(np.float32)
    a, b = table.copy(), table.copy()
    pa, pb = np.zeros(table.shape, np.int32), np.zeros(table.shape, np.int32)
    FusedStep(tiny_model).block(a, pa, a, T - 1, T, chain=True, write=True)
    monkeypatch.setattr(numba.config, "NUMBA_NUM_THREADS", threads)
    FusedStep(tiny_model).block(b, pb, b, T - 1, T, chain=True, write=True)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(pa, pb)


@pytest.mark.parametrize("P, n, chunk", [(1, 7, 3), (2, 41, 3), (3, 5, 1), (2, 1, 4)])
def test_dynamic_chunks_cover_every_heading_once(P, n, chunk):
    seen = []
    _dynamic(lambda p, i0, i1: seen.extend(range(i0, i1)), P, n, chunk)
    assert sorted(seen) == list(range(n))

    def fails(p, i0, i1):
        if i0 == 0:
            raise RuntimeError("chunk 0")

    with pytest.raises(RuntimeError, match="chunk 0"):
        _dynamic(fails, P, n, chunk)


@numba.njit(nogil=True)
def _count_and_meet(p, P, sync, out, rounds):
    """Each thread adds its claims to out[p] and meets the others after every round (the block's pattern)."""
    for r in range(rounds):
        while True:
            got = atomic_add(sync, 16 + 8 * r, 1)
            if got >= 1000:
                break
            out[p] += 1
        atomic_add(sync, 0, 1)
        while atomic_load(sync, 0) < (r + 1) * P:
            if atomic_load(sync, 8) != 0:
                return
            relax()


@pytest.mark.parametrize("P", [1, 2, 3])
def test_threads_claim_every_chunk_once_and_meet_between_rounds(P):
    # More threads than cores (3 here on CI's 2) must still finish: the barrier yields the core.
    sync, out = np.zeros(16 + 8 * 5, np.int64), np.zeros(P, np.int64)
    _together(_count_and_meet, P, sync, out, 5)
    assert out.sum() == 5 * 1000
    assert sync[0] == 5 * P
    np.testing.assert_array_equal(sync[16::8], np.full(5, 1000 + P))  # each thread's last claim found none


def test_a_failing_thread_releases_the_others_waiting_for_it():
    def work(p, P, sync):
        if p == 1:
            raise RuntimeError("thread 1")
        _count_and_meet(p, P, sync, np.zeros(P, np.int64), 3)  # would wait for thread 1 forever

    with pytest.raises(RuntimeError, match="thread 1"):
        _together(work, 2, np.zeros(16 + 8 * 3, np.int64))


def test_host_change_is_the_table_difference_and_keeps_nan(tiny_model):
    # The block's change comes from the threads' pass that writes the table: per step the least and
    # largest new - old, and NaN as soon as one difference is NaN (the solver stops on a non-finite residual).
    T = tiny_model.occupancy.shape[0]
    shape = (T, *tiny_model.state_cost.shape)
    old = np.random.default_rng(11).uniform(0, 50, shape).astype(np.float32)
    step = FusedStep(tiny_model)
    value, policy = old.copy(), np.zeros(shape, np.int32)
    change = step.block(value, policy, old, T - 1, 3, chain=False, write=True)
    for i, k in enumerate((T - 1, T - 2, T - 3)):
        want_v, want_p = step(old[(k + 1) % T], k)
        np.testing.assert_array_equal(value[k], want_v)
        np.testing.assert_array_equal(policy[k], want_p)
        assert tuple(change[i]) == ((want_v - old[k]).min(), (want_v - old[k]).max())
    old[T - 3, 2, 3, 1] = np.nan  # step T - 3's old value, which no computed step reads
    change = step.block(old.copy(), policy, old, T - 1, 3, chain=False, write=False)
    assert np.isnan(change[2]).all() and not np.isnan(change[:2]).any()


def test_wide_kernels_and_float64(tiny_problem):
    # Wide noise (kernels 6 or more nodes wide: another generated kernel) in float64, against the direct sums.
    jax.config.update("jax_enable_x64", True)
    try:
        problem = tiny_problem.replace(sigma=(0.3, 0.25, 0.2))
        model = build_model(problem, Grid.for_problem(problem, **TINY_GRID_KW), dtype="float64")
        assert model.widths[0] >= 6 and model.widths[0] != model.widths[1]
        X, Y, H = model.state_cost.shape
        v_next = np.random.default_rng(7).uniform(0, 50, (X, Y, H))
        step = FusedStep(model)
        for k in range(2):
            want = np.asarray(q_values_step(model, jnp.asarray(v_next), jnp.int32(k))).reshape(X, Y, H, -1)
            got_v, got_p = step(v_next, k)
            assert got_v.dtype == np.float64
            np.testing.assert_allclose(got_v, want.min(-1), rtol=1e-12, atol=1e-10)
            np.testing.assert_array_equal(got_p, want.argmin(-1))
    finally:
        jax.config.update("jax_enable_x64", False)


def test_a_kernel_is_compiled_once_per_width_pair(tiny_problem, tiny_model):
    FusedStep(tiny_model)(np.zeros(tiny_model.state_cost.shape, np.float32), 0)
    before = kernels.cache_info()
    other = build_model(tiny_problem.replace(Q=7.0), Grid.for_problem(tiny_problem, **TINY_GRID_KW))
    assert other.widths == tiny_model.widths
    FusedStep(other)(np.zeros(other.state_cost.shape, np.float32), 0)
    after = kernels.cache_info()
    assert after.misses == before.misses and after.hits > before.hits


def test_host_evaluation_is_the_policy_backup(tiny_model):
    # The fused evaluation step against the XLA one, for a random policy.
    X, Y, H = tiny_model.state_cost.shape
    rng = np.random.default_rng(11)
    v_next = rng.uniform(0, 50, (X, Y, H)).astype(np.float32)
    policy = rng.integers(0, tiny_model.control_cost.size, (X, Y, H)).astype(np.int32)
    step = FusedStep(tiny_model)
    for k in range(3):
        want = evaluate_step(tiny_model, jnp.asarray(v_next), jnp.int32(k), jnp.asarray(policy))
        np.testing.assert_allclose(step.evaluate(v_next, k, policy), want, rtol=1e-6, atol=1e-4)


@pytest.mark.parametrize("sweep", ["backward", "synchronous"])
def test_fused_policy_iteration_solves_to_the_windows_table(tiny_model, sweep):
    # (tol above the float32 rounding floor of values near 300, about 1e-4.)
    settings = dict(tol=1e-3, max_iter=100, eval_sweeps=2, sweep=sweep)
    got = solve_model(tiny_model, SolverSettings(**settings, kernel="fused"), progress=False)
    ref = solve_model(tiny_model, SolverSettings(**settings, kernel="windows"), progress=False)
    assert got.kernel == "fused" and got.converged and ref.converged and got.eval_sweeps > 0
    np.testing.assert_allclose(got.value, ref.value, rtol=0, atol=got.error_bound + ref.error_bound)
    np.testing.assert_array_equal(got.policy, ref.policy)
