"""The installable package: its files read through importlib.resources, the `calligrax` command,
and a built wheel that holds them and works outside the repository."""

from __future__ import annotations

import fnmatch
import importlib
import importlib.util
import os
import subprocess
import sys
import tomllib
import zipfile
from importlib import metadata
from pathlib import Path

import pytest

import calligrax  # noqa: F401  (XLA flags before jax)
from calligrax import __main__ as command
from calligrax import resources
from calligrax.errors import CalligraxError, ConfigError
from calligrax.task import glyphs
from calligrax.train.config import TrainConfig, resolve_config
from calligrax.world import scene

REPO = Path(__file__).resolve().parents[1]
PACKAGE = REPO / "calligrax"


def package_files() -> list[str]:
    """Every file of the source package that a wheel must hold, relative to the repository."""
    return sorted(
        p.relative_to(REPO).as_posix()
        for p in PACKAGE.rglob("*")
        if p.is_file() and "__pycache__" not in p.parts
    )


def test_the_scene_loads_from_the_package_and_assets_xarm7_is_it():
    xml = resources.scene_xml()
    assert xml.is_file() and (xml.parent / "xarm7.xml").is_file()
    assert scene.scene_ids(scene.load_model()).camera >= 0
    assert (REPO / "assets" / "xarm7").resolve() == xml.parent.resolve()


def test_every_named_config_loads():
    names = resources.config_names()
    assert {"default", "plain", "full", "wide", "wide_gpu"} <= set(names)
    for name in names:
        assert isinstance(resolve_config([name]), TrainConfig)


def test_the_character_lists_load_and_kanjivg_has_them():
    assert resources.character_list_names() == ["default", "heldout", "wide"]
    assert resources.DEFAULT_CHARACTERS == "一人あ永書" == TrainConfig().data.characters
    covered = glyphs.available_characters()
    for name in resources.character_list_names():
        chars = resources.character_list(name)
        assert chars and set(chars) <= covered, name
    with pytest.raises(
        CalligraxError, match=r"no character list 'nope'; there are: default, heldout, wide"
    ):
        resources.character_list("nope")


def test_no_module_finds_files_from_its_source_path():
    for path in PACKAGE.rglob("*.py"):
        text = path.read_text(encoding="utf-8")
        assert "__file__" not in text and "parents[" not in text, path


def test_the_command_runs_each_verb_as_python_m_does(capsys):
    assert list(command.VERBS) == ["train", "eval", "write", "expert", "demos", "data"]
    for verb in command.VERBS:
        with pytest.raises(SystemExit) as exit_:
            command.main([verb, "--help"])
        assert exit_.value.code == 0
        assert capsys.readouterr().out.startswith(f"usage: calligrax {verb} ")
        # It is the `main` of the module `python -m calligrax.VERB` runs (as runpy finds it).
        name = f"calligrax.{verb}"
        if importlib.util.find_spec(name).submodule_search_locations is not None:
            name += ".__main__"
        assert command.VERBS[verb][0] is importlib.import_module(name).main
    assert command.main(["--help"]) == 0 and "expert  the scripted" in capsys.readouterr().out
    assert command.main([]) == 2 and capsys.readouterr().err.startswith("usage: calligrax VERB")
    with pytest.raises(ConfigError, match=r"unknown verb 'nope': expected one of train, eval"):
        command.main(["nope"])


def test_pyproject_ships_every_resource_and_names_the_command():
    project = tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))
    assert project["project"]["scripts"] == {"calligrax": "calligrax.__main__:run"}
    globs = project["tool"]["setuptools"]["package-data"]["calligrax"]
    data = [f for f in package_files() if not f.endswith(".py")]
    assert data and all(any(fnmatch.fnmatch(f, f"calligrax/{g}") for g in globs) for f in data)


@pytest.mark.slow
def test_a_built_wheel_holds_every_file_and_works_outside_the_repository(tmp_path):
    # Offline with the installed setuptools when it is new enough (77: the SPDX license field),
    # else pip builds in isolation with one from its index.
    flags = ["--no-build-isolation"] if _setuptools_major() >= 77 else []
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", *flags, str(REPO), "-w",
         str(tmp_path / "wheel")],
        check=True, cwd=tmp_path,
    )  # fmt: skip
    (wheel,) = (tmp_path / "wheel").glob("calligrax-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    assert set(package_files()) <= names
    assert any(n.endswith("scene.xml") for n in names)
    entry = next(n for n in names if n.endswith(".dist-info/entry_points.txt"))
    assert "calligrax = calligrax.__main__:run" in zipfile.ZipFile(wheel).read(entry).decode()

    site = tmp_path / "site"
    subprocess.run(
        [sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target", str(site),
         str(wheel)],
        check=True,
    )  # fmt: skip
    probe = (
        "import calligrax; from calligrax.world import scene; "
        "from calligrax.train.config import resolve_config; "
        "scene.load_model(); cfg = resolve_config(['wide']); "
        "print(calligrax.__file__, len(cfg.data.characters))"
    )
    env = {**os.environ, "PYTHONPATH": str(site)}
    out = subprocess.run(
        [sys.executable, "-c", probe], cwd=tmp_path, env=env, check=True, capture_output=True,
        text=True,
    ).stdout.split()  # fmt: skip
    assert Path(out[0]).is_relative_to(site) and out[1] == "120"


def _setuptools_major() -> int:
    try:
        return int(metadata.version("setuptools").split(".")[0])
    except metadata.PackageNotFoundError:
        return 0
