"""The files calligrax ships inside the package, read through `importlib.resources`.

`assets/xarm7/` holds the MuJoCo scene (the repository's top-level `assets/xarm7` links here),
`configs/` the named training configs, `characters/` the character lists. An installed wheel
finds them as a checkout does; what calligrax generates (runs, demonstrations) goes to the
working directory instead.
"""

from __future__ import annotations

import atexit
import contextlib
import functools
from importlib import resources
from importlib.resources.abc import Traversable
from pathlib import Path

from calligrax.errors import CalligraxError

PACKAGE = resources.files("calligrax")
SCENE_DIR = PACKAGE / "assets" / "xarm7"
"""The MJCF of the xArm7 with its pen and the scene around it (`scene.xml`, `xarm7.xml`)."""
CONFIG_DIR = PACKAGE / "configs"
"""The named training configs, `NAME.json`."""
CHARACTER_DIR = PACKAGE / "characters"
"""The character lists, `NAME.txt`: one line of characters."""

_files = contextlib.ExitStack()
atexit.register(_files.close)


@functools.cache
def scene_dir() -> Path:
    """`SCENE_DIR` as a folder on disk (MuJoCo resolves the scene's `<include>` there)."""
    return _files.enter_context(resources.as_file(SCENE_DIR))


def scene_xml() -> Path:
    """The path of the packaged `scene.xml`."""
    return scene_dir() / "scene.xml"


def _names(folder: Traversable, suffix: str) -> list[str]:
    return sorted(p.name.removesuffix(suffix) for p in folder.iterdir() if p.name.endswith(suffix))


def config_names() -> list[str]:
    """The names of the packaged named configs."""
    return _names(CONFIG_DIR, ".json")


def character_list_names() -> list[str]:
    """The names of the packaged character lists."""
    return _names(CHARACTER_DIR, ".txt")


def character_list(name: str) -> str:
    """The characters of the list `name` (e.g. "wide", "heldout"), one string.

    Raises:
      CalligraxError: no list has that name, or its file is not one line of characters.
    """
    path = CHARACTER_DIR / f"{name}.txt"
    if not path.is_file():
        raise CalligraxError(
            f"no character list {name!r}; there are: {', '.join(character_list_names())}"
        )
    text = path.read_text(encoding="utf-8").removesuffix("\n")
    if not text or any(c.isspace() for c in text):
        raise CalligraxError(
            f"character list {path}: expected one line of characters with no spaces"
        )
    return text


def characters(text: str) -> str:
    """`text` itself, or the list it names as `@NAME` (`@wide`: `character_list("wide")`)."""
    return character_list(text[1:]) if text.startswith("@") else text


DEFAULT_CHARACTERS = character_list("default")
"""The characters the default recipe writes (`characters/default.txt`): 一人あ永書."""
