"""benchmarks/peers.py on its --quick grids: the peers solve the same MDP as gpi_jax.

Values are compared with ``|V_peer - V_gpi| <= 1e-3 * max(1, |V_gpi|)``: absolute 1e-3 where
``|V| <= 1``, relative 1e-3 where values are large (they reach ~2e3 cost units here, where
gpi_jax's float32 values alone carry ~1e-3 of rounding). Greedy controls must agree on every
state except ties (the peer's control within 1e-6 relative of the minimum of gpi_jax's Q).
"""

from __future__ import annotations

import pathlib
import sys

import pytest

pytest.importorskip("quantecon")
pytest.importorskip("mdptoolbox")

ROOT = pathlib.Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "benchmarks"))

import peers  # noqa: E402

pytestmark = pytest.mark.slow  # see pyproject's markers: left out by -m 'not slow'


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    # In this process (no spawn): the same code path, minus the per-solve processes and memory figures.
    return peers.run_benchmark(peers.QUICK["sizes"], nv=peers.QUICK["nv"], nw=peers.QUICK["nw"], isolate=False,
                               workdir=tmp_path_factory.mktemp("peers"), log=lambda *a: None)


def test_blockwise_export_is_to_csr(quick):
    for row in quick["rows"]:
        assert row["export"]["verified_against_to_csr"] is True
        assert row["export"]["max_row_sum_dev"] < 1e-5


def test_every_peer_ran(quick):
    assert not quick["stopped"]
    for row in quick["rows"]:
        assert set(row["peers"]) == set(peers.PEERS)
        for name, r in row["peers"].items():
            assert r["ok"], (name, r.get("error"))


def test_values_agree(quick):
    for row in quick["rows"]:
        assert row["reference"]["ok"]
        g = row["gpi_jax"]
        assert g["dtype"] == "float64" and g["warm_same_value"] and g["warm_compile_s"] < g["compile_s"]
        # Every solver is asked for ||V - V*|| <= tol; gpi_jax and QuantEcon guarantee it.
        tol = 5e-4
        assert row["reference"]["gpi_max_abs_err"] <= tol
        for name in ("qe_vi", "qe_mpi"):
            r = row["peers"][name]
            assert r["max_abs_err_vs_ref"] <= tol and r["max_abs_v_diff"] <= 2 * tol, (row["n"], name, r)
        # pymdptoolbox bounds V only in span (see the benchmark's docstring): relative agreement.
        for name, r in row["peers"].items():
            assert r["max_rel_v_diff"] <= 1e-3, (row["n"], name, r["max_abs_v_diff"], r["max_abs_v"])


def test_greedy_controls_agree_up_to_ties(quick):
    for row in quick["rows"]:
        for name, r in row["peers"].items():
            assert r["non_tie_differences"] == 0, (row["n"], name, r)
            assert r["same_control_share"] + r["tie_share"] == pytest.approx(1.0)


def test_cli_quick_writes_json_and_png(tmp_path, monkeypatch):
    monkeypatch.setattr(peers, "QUICK", dict(sizes=(3,), nv=3, nw=3))
    assert peers.main(["--quick", "--solvers", "qe_mpi", "--out", str(tmp_path)]) == 0
    assert (tmp_path / "peers_quick.json").is_file() and (tmp_path / "peers_quick.png").stat().st_size > 0
