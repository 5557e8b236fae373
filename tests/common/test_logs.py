import contextlib
import io
import logging

from services.common.logs import FaultCounter, setup_logging


def test_the_log_follows_stderr_when_it_is_swapped_after_setup():
    setup_logging()
    for _ in range(2):  # each swap gets the lines logged while it is in place, and only those
        with contextlib.redirect_stderr(io.StringIO()) as buf:
            logging.getLogger("pf.test").warning("swapped stderr %d", id(buf))
        assert f"swapped stderr {id(buf)}" in buf.getvalue()
        assert buf.getvalue().count("swapped stderr") == 1


def test_fault_counter_logs_the_first_and_the_powers_of_ten(caplog):
    faults = FaultCounter(logging.getLogger("pf.test.faults"))
    with caplog.at_level(logging.WARNING, logger="pf.test.faults"):
        for i in range(120):
            faults.count("bad_frame", f"frame {i}")
    assert faults["bad_frame"] == 120 and faults.snapshot() == {"bad_frame": 120}
    logged = [r.getMessage() for r in caplog.records if r.name == "pf.test.faults"]
    assert len(logged) == 3  # the 1st, the 10th and the 100th
    assert "frame 0" in logged[0] and "10 so far" in logged[1] and "100 so far" in logged[2]
