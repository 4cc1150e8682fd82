"""The benchmarks' number lists (--copies, --clients, --workers, --batch-sizes): a bad list is a
usage error before any work starts."""

from __future__ import annotations

import pytest

from benchmarks import bench_merge, bench_teachers
from benchmarks.report import int_list


def test_a_list_parses_to_its_numbers() -> None:
    assert int_list(0)("0,1,12") == [0, 1, 12]


BAD_LISTS = [("abc", "not a comma-separated list"), ("1.5", "not a comma-separated list"), ("2,0", "at least 1")]


@pytest.mark.parametrize(("text", "needle"), BAD_LISTS)
def test_a_bad_list_is_a_usage_error_before_any_merge(text: str, needle: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_info:
        bench_merge.main(["--dataset", "no_such_dataset", "--copies", text])
    assert exit_info.value.code == 2
    assert needle in capsys.readouterr().err


def test_teacher_batch_sizes_are_a_list_or_probe(capsys: pytest.CaptureFixture[str]) -> None:
    assert bench_teachers._batch_sizes("probe") is None and bench_teachers._batch_sizes("1,4") == [1, 4]
    with pytest.raises(SystemExit) as exit_info:
        bench_teachers.main(["--teachers", "no_such_teacher", "--batch-sizes", "4,x"])
    assert exit_info.value.code == 2
    assert "not a comma-separated list" in capsys.readouterr().err
