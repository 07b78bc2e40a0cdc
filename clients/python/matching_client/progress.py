"""Progress of a run of episodes, one line per finished episode: the tally and the time left."""

from __future__ import annotations


def _clock(seconds: float) -> str:
    seconds = max(0, round(seconds))
    return f"{seconds // 60}:{seconds % 60:02d}"


def episode_progress(done: int, total: int, successes: int, elapsed_s: float) -> str:
    """`done` of `total` episodes finished, `successes` of them succeeded, `elapsed_s` seconds
    since the first began: the line that reports it, with the time left at the mean pace so far."""
    if not 0 < done <= total or not 0 <= successes <= done:
        raise ValueError(f"episode_progress: done {done}, total {total}, successes {successes}")
    left = elapsed_s / done * (total - done)
    return f"{done}/{total} done, {successes}/{done} succeeded, {_clock(elapsed_s)} elapsed, eta {_clock(left)}"
