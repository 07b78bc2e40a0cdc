import pytest

from matching_client.progress import episode_progress


def test_the_tally_and_the_time_left_at_the_pace_so_far() -> None:
    assert episode_progress(2, 10, 1, 60.0) == "2/10 done, 1/2 succeeded, 1:00 elapsed, eta 4:00"
    assert episode_progress(10, 10, 10, 125.4).endswith("2:05 elapsed, eta 0:00")


def test_impossible_counts_are_refused() -> None:
    with pytest.raises(ValueError, match="done 0"):
        episode_progress(0, 10, 0, 1.0)
    with pytest.raises(ValueError, match="successes 3"):
        episode_progress(2, 10, 3, 1.0)
