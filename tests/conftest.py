"""Suite-wide set-up: the processes the tests start write their temporary files inside pytest's own folder.

A failed fleet run keeps its log folder on purpose (`lunarfleet-*`, named in its error), and many tests
make runs fail on purpose: with TMPDIR pointed here, those folders go with pytest's retention policy
(pyproject.toml) instead of piling up in the machine's temporary folder. Ray keeps its own short path,
since its session sockets must fit a Unix socket's 107 bytes.
"""
from __future__ import annotations

import os
import tempfile

import pytest


@pytest.fixture(scope="session", autouse=True)
def run_folders_inside_pytests_temp(tmp_path_factory: pytest.TempPathFactory):
    before = {k: os.environ.get(k) for k in ("TMPDIR", "RAY_TMPDIR")}
    os.environ.setdefault("RAY_TMPDIR", tempfile.gettempdir())
    os.environ["TMPDIR"] = str(tmp_path_factory.mktemp("runs"))
    yield
    for key, value in before.items():
        if value is None:
            os.environ.pop(key, None)
        else:
            os.environ[key] = value
