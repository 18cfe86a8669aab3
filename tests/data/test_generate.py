"""`calligrax.demos`: its arguments are checked before any rollout."""

from __future__ import annotations

import pytest

from calligrax.data import generate
from calligrax.errors import ConfigError


def test_arguments_are_refused_before_any_rollout(tmp_path):
    with pytest.raises(ConfigError, match=r"--characters is empty: give one or more"):
        generate.generate("", 1, tmp_path / "d")
    with pytest.raises(ConfigError, match=r"--per-character 0: must be at least 1"):
        generate.generate("一", 0, tmp_path / "d")
    (tmp_path / "file").write_text("x")
    with pytest.raises(ConfigError, match=r"--out .*file exists and is not a folder"):
        generate.generate("一", 1, tmp_path / "file")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]
