"""``tests/run_suite.py``: only tests whose worker crashed are run again, and only when every
failure of the run was such a crash."""

from run_suite import crashed_only

CRASH = (
    "worker 'gw0' crashed while running 'tests/test_a.py::test_x[p-1]'\n"
    "=== short test summary info ===\n"
    "FAILED tests/test_a.py::test_x[p-1] - worker 'gw0' crashed while running 'tests/te...\n"
)


def test_a_run_whose_only_failure_is_a_crash_names_the_crashed_test():
    assert crashed_only(CRASH) == ["tests/test_a.py::test_x[p-1]"]


def test_a_failed_assertion_beside_a_crash_means_nothing_is_run_again():
    assert crashed_only(CRASH + "FAILED tests/test_b.py::test_y - assert 1 == 2\n") == []
    assert crashed_only(CRASH + "ERROR tests/test_b.py::test_z - RuntimeError\n") == []


def test_a_run_without_a_crash_runs_nothing_again():
    assert crashed_only("FAILED tests/test_b.py::test_y - assert 1 == 2\n") == []
    assert crashed_only("1 passed in 0.1s\n") == []
