"""Grid-MDP tables: N-D round trips, the seal, and refusals of another MDP or a damaged file."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from gpi_jax import GridMDP, SolverSettings, load_mdp_policy, load_mdp_table, save_mdp_table, solve_mdp
from gpi_jax.io.tables import TableError


def _mdp(**changes) -> GridMDP:
    def step(k, x, u, xp):
        return xp.stack([x[..., 0] + 0.2 * x[..., 1], 0.9 * x[..., 1] + 0.2 * u[..., 0], x[..., 2] + 0.3], -1)

    def cost(k, x, u, xp):
        return x[..., 0] ** 2 + 0.1 * x[..., 1] ** 2 + 0.01 * u[..., 0] ** 2 + 0.0 * x[..., 2]

    kw = dict(step=step, cost=cost, axes=[np.linspace(-1, 1, 7), np.linspace(-1, 1, 5),
                                          -np.pi + 2 * np.pi * np.arange(6) / 6],
              controls=np.array([[-1.0], [0.0], [1.0]]), sigma=(0.0, 0.05, 0.1), gamma=0.9,
              periodic=[False, False, True], steps=2)
    return GridMDP(**{**kw, **changes})


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    mdp = _mdp()
    res = solve_mdp(mdp, SolverSettings(tol=1e-5, max_iter=2000, eval_sweeps=0))
    path = save_mdp_table(tmp_path_factory.mktemp("mdp") / "three_d.h5", mdp, res)
    return mdp, res, path


def test_a_three_dimensional_table_round_trips(saved):
    mdp, res, path = saved
    table = load_mdp_table(path, mdp)
    assert table.value.shape == (2, 7, 5, 6) and np.array_equal(table.policy_index, res.policy_index)
    np.testing.assert_array_equal(table.value, res.value.astype(np.float32))
    assert table.solver["method"] == "value_iteration" and table.solver["converged"]
    pol = load_mdp_policy(path, mdp)
    x = (mdp.axes[0][2], mdp.axes[1][3], mdp.axes[2][4])
    np.testing.assert_allclose(pol(1, x), mdp.controls[res.policy_index[1, 2, 3, 4]], atol=1e-6)


@pytest.mark.parametrize("change, field", [
    (dict(gamma=0.8), "gamma"),
    (dict(sigma=(0.0, 0.05, 0.2)), "sigma"),
    (dict(cost=lambda k, x, u, xp: x[..., 0] ** 2 + 0.0 * u[..., 0]), "cost"),
    (dict(step=lambda k, x, u, xp: x + 0.0 * u[..., :1]), "step"),
    (dict(controls=np.array([[-2.0], [0.0], [2.0]])), "controls"),
    (dict(axes=[np.linspace(-1, 1, 7), np.linspace(-2, 2, 5), -np.pi + 2 * np.pi * np.arange(6) / 6]), "axes[1]"),
])
def test_a_table_of_another_mdp_is_refused_naming_the_field(saved, change, field):
    _, _, path = saved
    with pytest.raises(TableError, match=f"another MDP: .*{field.replace('[', '.').replace(']', '.')}"):
        load_mdp_policy(path, _mdp(**change))


def test_a_tampered_unconverged_or_foreign_file_is_refused(saved, tmp_path):
    mdp, res, path = saved
    bad = tmp_path / "bad.h5"
    data = bytearray(path.read_bytes())
    data[-100] ^= 0xFF
    bad.write_bytes(bytes(data))
    with pytest.raises(TableError, match="seal|digest"):
        load_mdp_table(bad)
    # unconverged: a residual above tol, as converged=False with a recorded tol must have
    loose = save_mdp_table(tmp_path / "loose.h5", mdp, dataclasses.replace(res, converged=False, residual=1.0))
    with pytest.raises(TableError, match="did not converge"):
        load_mdp_table(loose)
    assert load_mdp_table(loose, allow_unconverged=True).solver["converged"] is False
    with pytest.raises(ValueError, match="shape"):
        save_mdp_table(tmp_path / "x.h5", _mdp(steps=1), res)
    with pytest.raises(TableError, match="does not exist"):
        load_mdp_table(tmp_path / "missing.h5")


@pytest.mark.parametrize("ring", [None, 2])
def test_a_checkpointed_solve_resumes_to_the_uninterrupted_result(tmp_path, monkeypatch, ring):
    from gpi_jax.dp import checkpoint as ck
    from gpi_jax.dp import loop
    from gpi_jax.dp.checkpoint import CheckpointError

    if ring:  # the device keeps 2 residuals: the checkpoints and the resumed history come from the host's
        monkeypatch.setattr(loop, "HISTORY", ring)
    mdp = _mdp()
    settings = SolverSettings(tol=1e-5, max_iter=2000, eval_sweeps=0)
    whole = solve_mdp(mdp, settings)
    ckpt = tmp_path / "solve.ckpt"
    np.testing.assert_array_equal(solve_mdp(mdp, settings, checkpoint=ckpt, checkpoint_every=0.0).value, whole.value)

    # killed after its third checkpoint (blocks of 1, 2 and 4 iterations), then resumed
    save, writes = ck.save_checkpoint, []

    def dies_after_three(path, arrays, counters, identity):
        save(path, arrays, counters, identity)
        writes.append(counters["iteration"])
        if len(writes) == 3:
            raise KeyboardInterrupt

    monkeypatch.setattr(ck, "save_checkpoint", dies_after_three)
    with pytest.raises(KeyboardInterrupt):
        solve_mdp(mdp, settings, checkpoint=ckpt, checkpoint_every=0.0)
    monkeypatch.setattr(ck, "save_checkpoint", save)
    assert writes == ([1, 3, 7] if ring is None else [1, 3, 5])  # blocks of 1, 2, then at most the ring's 2
    resumed = solve_mdp(mdp, settings, checkpoint=ckpt, resume=True)
    np.testing.assert_array_equal(resumed.value, whole.value)
    np.testing.assert_array_equal(resumed.policy_index, whole.policy_index)
    assert resumed.iterations == whole.iterations and resumed.residual == whole.residual
    assert resumed.residual_history == whole.residual_history
    with pytest.raises(CheckpointError, match="gamma: checkpoint 0.9 vs 0.8"):
        solve_mdp(_mdp(gamma=0.8), settings, checkpoint=ckpt, resume=True)
    with pytest.raises(CheckpointError, match="method: checkpoint 'value_iteration' vs 'policy_iteration'"):
        solve_mdp(mdp, dataclasses.replace(settings, policy_iteration=True), checkpoint=ckpt, resume=True)
    with pytest.raises(ValueError, match="resume=True needs"):
        solve_mdp(mdp, settings, resume=True)


@pytest.mark.slow
def test_a_solve_split_over_two_devices_is_the_same_bit_for_bit_on_both_paths():
    import subprocess
    import sys
    import textwrap
    from pathlib import Path

    code = textwrap.dedent(f"""
        import dataclasses
        import jax
        jax.config.update("jax_num_cpu_devices", 2)
        import sys
        import numpy as np
        sys.path.insert(0, {str(Path(__file__).parent)!r})
        from test_mdp_tables import _mdp
        from gpi_jax import SolverSettings, solve_mdp
        st = SolverSettings(tol=1e-5, max_iter=2000)
        assert jax.local_device_count() == 2
        odd = [np.linspace(-1, 1, 7), np.linspace(-1, 1, 5), -np.pi + 2 * np.pi * np.arange(5) / 5]  # 175 states
        from gpi_jax import ExplicitMDP
        rng = np.random.default_rng(0)
        Q = (rng.random((2100, 3, 2100)) < 0.003) + 1e-3 * (np.arange(2100) == 0)
        explicit = ExplicitMDP(R=rng.random((2100, 3)), Q=Q / Q.sum(-1, keepdims=True), gamma=0.9)  # 2 chunks
        for path, mdp in (("stored", _mdp()), ("matrix-free", _mdp()), ("stored", _mdp(axes=odd)),
                          ("stored", explicit)):
            a, b = (solve_mdp(mdp, dataclasses.replace(st, devices=n), path=path, chunk=7) for n in (1, 2))
            same = (np.array_equal(a.value, b.value), np.array_equal(a.policy_index, b.policy_index))
            print(*same, a.iterations == b.iterations)
        try:
            solve_mdp(_mdp(), dataclasses.replace(st, devices=3), path="stored")
        except ValueError as exc:
            print("refused:", exc)
    """)
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]
    lines = run.stdout.splitlines()
    assert lines[:4] == ["True True True"] * 4  # the odd state count padded over the two devices
    assert "devices=3 but this process has 2 local devices" in lines[4]


def test_a_finite_horizon_table_keeps_its_terminal_stage_and_its_policy_its_stages(tmp_path):
    from gpi_jax import MDPPolicy, simulate_mdp
    from gpi_jax.dp.grid_mdp import node_states

    mdp = GridMDP(step=lambda k, x, u, xp: x + 0.1 * u, cost=lambda k, x, u, xp: (x[..., 0] - 0.05 * k) ** 2,
                  axes=[np.linspace(-1, 1, 17)], controls=np.linspace(-1, 1, 5), sigma=[0.05], gamma=1.0,
                  horizon=6, terminal=lambda x, xp: 3 * x[..., 0] ** 2)
    r = solve_mdp(mdp)
    path = save_mdp_table(tmp_path / "h.h5", mdp, r)
    table = load_mdp_table(path, mdp)
    assert table.value.shape == (7, 17) and table.mdp["horizon"] == 6
    np.testing.assert_array_equal(table.value, r.value.astype(np.float32))
    np.testing.assert_array_equal(table.policy_index[:6], r.policy_index)
    x = node_states(mdp)
    lookup, ahead = load_mdp_policy(path, mdp), load_mdp_policy(path, mdp, mode="lookahead")
    for k in range(6):  # on the nodes the lookahead on the stored value is the solver's policy, terminal included
        want = mdp.controls[r.policy_index[k], 0]
        np.testing.assert_allclose([ahead(k, xi)[0] for xi in x], want)
        np.testing.assert_allclose([lookup(k, xi)[0] for xi in x], want)
    assert lookup(40, x[3]) == lookup(5, x[3])  # past the horizon: its last stage
    with pytest.raises(ValueError, match="at most 6"):
        simulate_mdp(mdp, MDPPolicy(mdp, r.policy_index), [0.0], steps=7, seeds=[0])
    other = GridMDP(**{**{f: getattr(mdp, f) for f in ("step", "cost", "axes", "controls", "sigma")},
                       "gamma": 1.0, "horizon": 5})
    with pytest.raises(TableError, match="horizon"):
        load_mdp_table(path, other)


def test_bad_paths_and_arguments_are_refused_by_the_documented_errors(saved, tmp_path):
    mdp, res, path = saved
    with pytest.raises(TypeError, match="result must be the SolveResult"):
        save_mdp_table(tmp_path / "t.h5", mdp, None)
    with pytest.raises(ValueError, match="cannot be written"):
        save_mdp_table(tmp_path / ("y" * 300 + ".h5"), mdp, res)
    afile = tmp_path / "a_file"
    afile.write_text("not a folder")
    with pytest.raises(ValueError, match="which is not a directory"):
        save_mdp_table(afile / "t.h5", mdp, res)
    assert afile.read_text() == "not a folder"
    with pytest.raises(TableError, match="cannot be read"):
        load_mdp_table(tmp_path / ("x" * 5000 + ".h5"))
    with pytest.raises(TypeError, match="allow_unconverged must be True or False"):
        load_mdp_table(path, allow_unconverged="no")


def test_the_pair_export_refuses_what_is_not_a_grid_mdp():
    from gpi_jax.io.csr import to_sa_pairs

    with pytest.raises(TypeError, match="mdp must be a GridMDP"):
        to_sa_pairs(None)
