"""The CPU fast path: calligrax turns XLA's fusion emitters off unless the user chose otherwise."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from calligrax import _platform


def test_adds_flag_to_empty_environment(monkeypatch):
    monkeypatch.setattr(_platform, "flag_supported", lambda: True)
    env: dict[str, str] = {}
    assert _platform.configure_xla(env) == env["XLA_FLAGS"]
    assert env["XLA_FLAGS"].split() == [
        "--xla_cpu_use_fusion_emitters=false",
        "--xla_gpu_enable_triton_gemm=false",
    ]


def test_keeps_other_flags(monkeypatch):
    monkeypatch.setattr(_platform, "flag_supported", lambda: True)
    env = {"XLA_FLAGS": "--xla_force_host_platform_device_count=4"}
    _platform.configure_xla(env)
    assert env["XLA_FLAGS"].split() == [
        "--xla_force_host_platform_device_count=4",
        "--xla_cpu_use_fusion_emitters=false",
        "--xla_gpu_enable_triton_gemm=false",
    ]


def test_user_choice_wins():
    env = {"XLA_FLAGS": "--xla_cpu_use_fusion_emitters=true --xla_gpu_enable_triton_gemm=true"}
    _platform.configure_xla(env)
    assert env["XLA_FLAGS"] == (
        "--xla_cpu_use_fusion_emitters=true --xla_gpu_enable_triton_gemm=true"
    )


def test_import_sets_flag_before_jax_backend_starts():
    code = (
        "import os, calligrax, jax, jax.numpy as jnp; jnp.zeros(1).block_until_ready();"
        "print(os.environ['XLA_FLAGS'])"
    )
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    out = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=False
    )
    assert out.returncode == 0, out.stderr
    assert "--xla_cpu_use_fusion_emitters=false" in out.stdout
    assert "--xla_gpu_enable_triton_gemm=false" in out.stdout


def test_flag_is_left_out_where_xla_does_not_know_it(monkeypatch):
    # jaxlib 0.11's XLA aborts on the unknown flag: never set it there.
    monkeypatch.setattr(_platform, "_version", lambda dist: (0, 11, 2))
    env: dict[str, str] = {}
    _platform.configure_xla(env)
    assert env["XLA_FLAGS"] == "--xla_gpu_enable_triton_gemm=false"


def test_installed_jaxlib_supports_the_flag():
    # The tested CPU stack (jaxlib 0.10, the newest on PyPI here) gets the fast path.
    if _platform._version("jaxlib") >= (0, 11):
        pytest.skip("jaxlib >= 0.11: the flag no longer exists")
    assert _platform.flag_supported()


def test_the_cpu_is_split_in_two_unless_the_user_chose(monkeypatch):
    for cores, count in ((1, 1), (2, 2), (16, 2)):
        monkeypatch.setattr(os, "sched_getaffinity", lambda pid, n=cores: set(range(n)))
        assert _platform.cpu_devices() == count
    monkeypatch.setattr(_platform, "cpu_devices", lambda: 2)
    # A user's count in XLA_FLAGS or in jax's environment variable: left alone.
    assert not _platform.split_cpu({"XLA_FLAGS": "--xla_force_host_platform_device_count=3"})
    assert not _platform.split_cpu({"JAX_NUM_CPU_DEVICES": "3"})
    monkeypatch.setattr(_platform, "cpu_devices", lambda: 1)
    assert not _platform.split_cpu({})  # one core: one device


def test_import_splits_the_cpu_and_rollouts_keep_to_one_device():
    code = (
        "import calligrax, jax; from calligrax import _platform, devices;"
        "print(len(jax.devices()), _platform.cpu_split(), devices.training_mesh(16).size,"
        " devices.rollout_mesh().size)"
    )
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_NUM_CPU_DEVICES")}
    env["JAX_PLATFORMS"] = "cpu"
    out = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=False
    )
    assert out.returncode == 0, out.stderr
    n = _platform.cpu_devices()
    assert out.stdout.split() == [str(n), str(n > 1), str(n), "1"]
    # The user's count: rollouts split over it as training does.
    env["XLA_FLAGS"] = "--xla_force_host_platform_device_count=4"
    out = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=False
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["4", "False", "4", "4"]
