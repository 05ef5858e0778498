"""Log lines name their logger: python-can's own lines are not labelled 'motoekf'."""

import io
import logging

from motoekf.service import service_logging


def test_records_carry_their_loggers_name(monkeypatch):
    stream = io.StringIO()
    monkeypatch.setattr(service_logging.sys, "stderr", stream)
    monkeypatch.delenv("JOURNAL_STREAM", raising=False)
    root = logging.getLogger()
    saved = root.handlers[:], root.level
    try:
        service_logging.setup_logging()
        logging.getLogger("motoekf").warning("ours")
        logging.getLogger("can.interfaces.socketcan").warning("theirs")
    finally:
        root.handlers[:], level = saved
        root.setLevel(level)
    ours, theirs = stream.getvalue().splitlines()
    assert " motoekf WARNING: ours" in ours
    assert " can.interfaces.socketcan WARNING: theirs" in theirs and "motoekf" not in theirs
