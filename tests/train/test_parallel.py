"""Data-parallel training: 4 (forced) CPU devices train as one device does."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest
from helpers import run_processes
from tiny_train import tiny_config

import calligrax  # noqa: F401  (XLA flags before jax)
from calligrax import devices
from calligrax.errors import ConfigError
from calligrax.train import checkpoint
from calligrax.train.offline import Evaluator
from calligrax.train.step import TrainStep

TESTS = Path(__file__).parents[1]
STEPS = 50


def _env(**extra) -> dict:
    path = os.pathsep.join([str(TESTS), str(TESTS.parent)])
    # Without tests/conftest.py's one device, so that the XLA_FLAGS count passed here holds.
    env = {k: v for k, v in os.environ.items() if k != "JAX_NUM_CPU_DEVICES"}
    return {**env, "PYTHONPATH": path, "JAX_PLATFORMS": "cpu", **extra}


def _train_records(run_dir: Path) -> list[dict]:
    lines = (run_dir / "metrics.jsonl").read_text().splitlines()
    return [r for r in map(json.loads, lines) if r["split"] == "train"]


def _train(n_devices: int, demos: Path, run_dir: Path) -> list[dict]:
    env = _env(XLA_FLAGS=f"--xla_force_host_platform_device_count={n_devices}")
    cmd = [sys.executable, str(TESTS / "parallel_worker.py"), str(demos), str(run_dir), str(STEPS)]
    done = subprocess.run(cmd, check=False, env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    return _train_records(run_dir)


@pytest.fixture(scope="module")
def runs(demos_dir, tmp_path_factory):
    root = tmp_path_factory.mktemp("runs")
    return {n: (root / f"d{n}", _train(n, demos_dir, root / f"d{n}")) for n in (1, 4)}


def test_four_devices_train_as_one(runs):
    (_, one), (run4, four) = runs[1], runs[4]
    assert [r["step"] for r in one] == [r["step"] for r in four] == list(range(1, STEPS + 1))
    loss1, loss4 = np.array([r["loss"] for r in one]), np.array([r["loss"] for r in four])
    assert len(set(loss1.tolist())) > STEPS // 2  # a fresh batch each step: losses move
    np.testing.assert_allclose(loss4, loss1, rtol=2e-4)
    parallel = json.loads((run4 / "config.json").read_text())["parallel"]
    assert parallel == {"devices": 4, "processes": 1, "global_batch": 8, "per_device_batch": 2}


def test_a_four_device_checkpoint_loads_on_one(runs, demos_dir, dataset):
    run4, _ = runs[4]
    assert len(jax.devices()) == 1
    ckpt = checkpoint.load_checkpoint(run4)
    assert ckpt.step == STEPS
    # On one device, its weights give the validation errors the 4-device run measured.
    lines = (run4 / "metrics.jsonl").read_text().splitlines()
    [val] = [r for r in map(json.loads, lines) if r["split"] == "val"]
    cfg = tiny_config(demos_dir)
    t_V = dataset.val_idx_V
    t_V = t_V[np.linspace(0, len(t_V) - 1, cfg.data.val_windows).round().astype(int)]
    here = Evaluator(cfg, dataset).summary(ckpt.policy_params, t_V)
    keys = [k for k, v in val.items() if isinstance(v, float)]
    assert len(keys) > 3
    np.testing.assert_allclose([here[k] for k in keys], [val[k] for k in keys], rtol=1e-4)


def test_a_batch_that_does_not_split_is_refused(demos_dir, dataset):
    mesh = jax.sharding.Mesh(np.asarray(jax.devices()[:1]), ("devices",))
    assert devices.split(8, "batch_size", mesh) == 8
    fake = type("FakeMesh", (), {"size": 3})()
    with pytest.raises(ConfigError, match=r"batch_size=8 does not split over 3 devices"):
        devices.split(8, "batch_size", fake)
    assert TrainStep(tiny_config(demos_dir), dataset, mesh).per_device_batch == 4


def test_the_cpu_training_mesh_is_the_most_devices_that_divide_the_batch():
    code = (
        "import calligrax, jax; from calligrax import devices; "
        "print([devices.training_mesh(b).size for b in (8, 6, 5, 15, 12)], len(jax.devices()))"
    )
    env = _env(XLA_FLAGS="--xla_force_host_platform_device_count=4")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         check=False, timeout=300)  # fmt: skip
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split("\n")[0] == "[4, 3, 1, 3, 4] 4"


def test_distributed_environment_is_checked(monkeypatch):
    devices.initialize.cache_clear()  # a CLI test of this process may have called it
    monkeypatch.setenv("JAX_COORDINATOR_ADDRESS", "localhost:1234")
    monkeypatch.delenv("JAX_NUM_PROCESSES", raising=False)
    monkeypatch.delenv("JAX_PROCESS_ID", raising=False)
    with pytest.raises(ConfigError, match=r"JAX_NUM_PROCESSES, JAX_PROCESS_ID not"):
        devices.initialize()
    monkeypatch.setenv("JAX_NUM_PROCESSES", "2")
    monkeypatch.setenv("JAX_PROCESS_ID", "2")
    with pytest.raises(
        ConfigError, match=r"JAX_PROCESS_ID=2: must be in \[0, JAX_NUM_PROCESSES=2\)"
    ):
        devices.initialize()


def test_distributed_settings_are_checked_before_jax_sees_them(monkeypatch, capsys):
    monkeypatch.setenv("JAX_NUM_PROCESSES", "2")
    monkeypatch.setenv("JAX_PROCESS_ID", "1")
    for address in ("nohost", "host:abc", "localhost:99999", ":1234", "host:"):
        devices.initialize.cache_clear()
        monkeypatch.setenv("JAX_COORDINATOR_ADDRESS", address)
        with pytest.raises(ConfigError, match=r"JAX_COORDINATOR_ADDRESS=.*expected host:port"):
            devices.initialize()
    with socket.socket() as sock:  # a port nobody listens on
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    monkeypatch.setenv("JAX_COORDINATOR_ADDRESS", f"127.0.0.1:{port}")
    for bad in ("0", "soon", "nan"):
        devices.initialize.cache_clear()
        monkeypatch.setenv(devices.TIMEOUT_ENV, bad)
        with pytest.raises(ConfigError, match=rf"{devices.TIMEOUT_ENV}='{bad}': expected seconds"):
            devices.initialize()
    devices.initialize.cache_clear()
    monkeypatch.setenv(devices.TIMEOUT_ENV, "1.5")
    with pytest.raises(ConfigError, match=rf"coordinator at 127.0.0.1:{port} \(process 0\) did "
                       r"not answer in 1.5 s"):  # fmt: skip
        devices.initialize()
    assert f"waiting up to 1.5 s for the coordinator at 127.0.0.1:{port}" in capsys.readouterr().err
    devices.initialize.cache_clear()


def test_calligrax_distributed_without_a_cluster_is_one_line(tmp_path):
    script = "from calligrax import cli, devices\ncli.run_main(lambda argv: devices.initialize())"
    env = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_", "SLURM", "OMPI"))}
    for value, message in (("1", "but jax found no cluster to join"), ("yes", "set 1")):
        out = subprocess.run(
            [sys.executable, "-c", script], capture_output=True, text=True, check=False,
            env={**env, "CALLIGRAX_DISTRIBUTED": value}, timeout=300,
        )  # fmt: skip
        assert out.returncode == 1 and out.stderr.count("\n") == 1, out.stderr[-2000:]
        assert out.stderr.startswith("error: CALLIGRAX_DISTRIBUTED=") and message in out.stderr


@pytest.mark.slow
def test_two_processes_train_as_one_device(runs, demos_dir, tmp_path):
    # Two processes of one CPU device each, joined by jax.distributed over localhost (Gloo).
    cmd = [sys.executable, str(TESTS / "parallel_worker.py"), str(demos_dir), str(tmp_path / "r")]
    run_processes(
        [*cmd, str(STEPS)], env=_env(XLA_FLAGS="--xla_force_host_platform_device_count=1")
    )
    two = _train_records(tmp_path / "r")
    _, one = runs[1]
    np.testing.assert_allclose([r["loss"] for r in two], [r["loss"] for r in one], rtol=2e-4)
    parallel = json.loads((tmp_path / "r" / "config.json").read_text())["parallel"]
    assert parallel["devices"] == 2 and parallel["processes"] == 2
