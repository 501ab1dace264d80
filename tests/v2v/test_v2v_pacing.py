"""The receiver's wall-clock replay (ReplayPacer) on a fake monotonic clock: when it sleeps, what it skips."""
from types import SimpleNamespace

import pytest

from coff.v2v.nodes import Prefetched, ReplayPacer, _skip_frame


class FakeClock:
    """Monotonic seconds that move only when the receiver works or sleeps."""

    def __init__(self):
        self.now, self.sleeps = 1000.0, []

    def __call__(self) -> float:
        return self.now

    def sleep(self, seconds: float) -> None:
        assert seconds > 0
        self.sleeps.append(round(seconds, 9))
        self.now += seconds


def _replay(rate: float, work_s: list[float]):
    """Run a replay where frame i's processing takes work_s[i]; the skipped frames and each processed one's lag."""
    clock = FakeClock()
    pacer = ReplayPacer(rate, len(work_s), clock=clock, sleep=clock.sleep, wall_ns=lambda: 5 * 10**18)
    skipped, behind = [], {}
    for index, work in enumerate(work_s):
        if pacer.skips(index):
            skipped.append(index)
            continue
        behind[index] = pacer.behind_ms(index)
        clock.now += work
    return skipped, behind, clock, pacer


def test_a_fast_receiver_sleeps_until_each_capture_and_skips_nothing():
    skipped, behind, clock, _ = _replay(10.0, [0.04] * 4)
    assert skipped == [] and behind == {0: 0.0, 1: 0.0, 2: 0.0, 3: 0.0}
    assert clock.sleeps == [0.06] * 3  # frame 0 is captured as the loop starts


def test_a_slow_frame_skips_exactly_the_frames_whose_successor_is_captured_already():
    # free at 0.05: frame 1 waits for 0.1; at 0.35 frame 3 (0.3) is in: skip 2, run 3 (frame 4 is due at 0.4);
    # at 0.47 run 4 (frame 5 is due at 0.5); at 0.77 frames 6 (0.6) and 7 (0.7) are in: skip 5 and 6, run 7
    skipped, behind, clock, _ = _replay(10.0, [0.05, 0.25, 0.05, 0.12, 0.3, 0.05, 0.05, 0.05])
    assert skipped == [2, 5, 6]
    assert behind == pytest.approx({0: 0.0, 1: 0.0, 3: 50.0, 4: 70.0, 7: 70.0})
    assert clock.sleeps == [0.05]  # only before frame 1: never while behind


def test_the_last_frame_is_never_skipped_however_late():
    skipped, behind, _, _ = _replay(10.0, [1.0, 0.01, 0.01])
    assert skipped == [1] and behind[2] == pytest.approx(800.0)  # frame 2 runs although 800 ms late


def test_rate_zero_replays_back_to_back():
    skipped, behind, clock, pacer = _replay(0.0, [0.5, 0.5, 0.5])
    assert skipped == [] and clock.sleeps == [] and set(behind.values()) == {0.0}
    assert pacer.capture_ns(1) is None  # unpaced: a frame is captured when its processing starts


def test_capture_times_on_the_wall_clock_follow_the_rate():
    _, _, _, pacer = _replay(10.0, [0.0])
    assert [pacer.capture_ns(i) - 5 * 10**18 for i in range(3)] == [0, 100_000_000, 200_000_000]


def test_a_skipped_frame_is_a_stats_row_the_inbox_is_told_and_the_replay_reads_ahead_when_idle():
    reads, skipped = [], []
    dataset = SimpleNamespace(agent=lambda scenario, cav, stamp: reads.append(stamp) or f"cloud {stamp}")
    replay = Prefetched(dataset, "s", 1, ["a", "b", "c"])
    clock = FakeClock()
    pacer = ReplayPacer(10.0, 3, clock=clock, sleep=clock.sleep)
    clock.now += 0.25  # frame b (0.1) is in already when frame a could start
    assert pacer.skips(0)
    row = _skip_frame(replay, SimpleNamespace(skip=skipped.append), pacer, 0, "a")
    assert row == {"frame": "a", "index": 0, "skipped": True, "behind_ms": pytest.approx(250.0)} and skipped == ["a"]
    assert replay.agent("s", 1, "b") == "cloud b" and reads.count("b") == 1  # b was read ahead
    assert "c" not in replay._ahead  # nothing is read beside the frame's work (the reader holds the GIL)
    replay.read_ahead("b")  # the node is done with b and waits for its next capture
    assert replay._ahead["c"].result(timeout=10) == "cloud c"
    replay.read_ahead("b")
    assert replay.agent("s", 1, "c") == "cloud c" and reads.count("c") == 1  # read once, not twice
    replay.read_ahead("c")  # the last frame: nothing after it
    assert replay._ahead == {}
    replay.close()
