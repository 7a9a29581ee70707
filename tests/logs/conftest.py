"""Fixtures of the log-tool tests: the synthetic flight, written once per session."""

from __future__ import annotations

import pytest

from tests.logs import synth


@pytest.fixture(scope="session")
def flight(tmp_path_factory):
    """The synthetic flight's truth (``synth.Flight``); its tlog is at ``flight.path``."""
    return synth.write_flight(tmp_path_factory.mktemp("logs") / "flight.tlog")


@pytest.fixture(scope="session")
def flight_log(flight):
    """The synthetic flight read back (``reader.Tlog``)."""
    from sanm_companion.logs.reader import read_tlog
    return read_tlog(flight.path)


@pytest.fixture(scope="session")
def flight_summary(flight_log):
    from sanm_companion.logs.summary import summarize
    return summarize(flight_log)
