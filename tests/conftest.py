"""Shared test setup: no test writes the user's own station records.

`ulscal calibrate station` adds a record to ``$ULSCAL_STATION_DB`` (else a file under
``~/.local/share/ulscal``) after every calibration it writes; tests that run it without ``--db``
write into a temporary file instead (subprocesses inherit it).
"""

import os

import pytest


@pytest.fixture(scope="session", autouse=True)
def _station_records_in_a_temp_folder(tmp_path_factory):
    saved = os.environ.get("ULSCAL_STATION_DB")
    os.environ["ULSCAL_STATION_DB"] = str(tmp_path_factory.mktemp("station_records") / "station_records.sqlite")
    yield
    if saved is None:
        os.environ.pop("ULSCAL_STATION_DB", None)
    else:
        os.environ["ULSCAL_STATION_DB"] = saved
