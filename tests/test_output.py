"""Output files (jaxnmpc/output.py): strict JSON or nothing, empty CSV cells for None, and the
user's permissions."""

import os

import numpy as np
import pytest

from jaxnmpc import output


def test_json_writer_refuses_nan_and_infinity(tmp_path):
    for bad in (float("nan"), float("inf"), np.float32("nan"), [1.0, -np.inf]):
        with pytest.raises(ValueError, match="not JSON compliant"):
            output.write_json(tmp_path / "x.json", {"a": bad})
        assert not (tmp_path / "x.json").exists()
    assert not list(tmp_path.iterdir())  # no temporary file left behind


def test_csv_none_is_an_empty_cell(tmp_path):
    output.write_csv(tmp_path / "t.csv", [{"a": 1.5, "b": None}, {"a": None, "b": 2}])
    assert (tmp_path / "t.csv").read_text().splitlines() == ["a,b", "1.5,", ",2"]


@pytest.mark.parametrize("umask", [0o022, 0o077, 0o002])
def test_files_get_the_users_permissions(tmp_path, umask):
    old = os.umask(umask)
    try:
        output.write_json(tmp_path / "a.json", {"x": 1})
        output.write_csv(tmp_path / "a.csv", [{"x": 1}])
        (tmp_path / "ref").write_text("")  # what open() gives any file of this user
    finally:
        os.umask(old)
    want = (tmp_path / "ref").stat().st_mode & 0o777
    assert want == 0o666 & ~umask
    for name in ("a.json", "a.csv"):
        assert (tmp_path / name).stat().st_mode & 0o777 == want, name
