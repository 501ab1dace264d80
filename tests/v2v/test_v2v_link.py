"""The link model: serialisation on one shared channel, delay and seeded loss; the shaped inbox."""
import queue
import time

import numpy as np
import pytest

import coff.v2v.nodes as nodes
from coff.cli import build_parser, main
from coff.v2v.commands import _link
from coff.v2v.link import LinkModel, ShapedInbox, arrival_times
from coff.v2v.transport import Received

MS = 1e-3


def test_three_messages_at_once_queue_behind_each_other():
    # 100 kB = 800,000 bit; at 27 Mbit/s each occupies the channel 29.63 ms
    got = arrival_times([100_000] * 3, [0.0, 0.0, 0.0], LinkModel(rate_mbps=27.0))
    np.testing.assert_allclose(got, [29.6296 * MS, 59.2593 * MS, 88.8889 * MS], atol=1e-7)
    delayed = arrival_times([100_000] * 3, [0.0, 0.0, 0.0], LinkModel(rate_mbps=27.0, delay_ms=20.0))
    np.testing.assert_allclose(delayed, [49.6296 * MS, 79.2593 * MS, 108.8889 * MS], atol=1e-7)


def test_an_idle_channel_adds_only_airtime_and_delay():
    # 337,500 B is 100 ms at 27 Mbit/s: the second message finds the channel free again at 0.2 s
    got = arrival_times([337_500, 27_000], [0.0, 0.25], LinkModel(delay_ms=5.0))
    np.testing.assert_allclose(got, [0.105, 0.25 + 0.008 + 0.005], atol=1e-9)


def test_messages_go_through_in_send_order_and_answers_keep_input_order():
    # the second message was sent first; the first waits for the channel until 0.1 s
    got = arrival_times([27_000, 337_500], [0.05, 0.0], LinkModel())
    np.testing.assert_allclose(got, [0.108, 0.1], atol=1e-9)
    # equal send times keep the input order on the channel
    np.testing.assert_allclose(arrival_times([27_000, 337_500], [0.0, 0.0], LinkModel()), [0.008, 0.108], atol=1e-9)
    assert arrival_times([], [], LinkModel()) == []
    with pytest.raises(ValueError, match="2 sizes but 1 send times"):
        arrival_times([1, 2], [0.0], LinkModel())


def test_loss_is_seeded_and_a_lost_message_still_uses_its_airtime():
    n, loss = 4000, 0.25
    sizes, sends = [1000] * n, list(np.arange(n) * 1e-4)  # 1000 B = 0.296 ms: the channel stays busy
    clean = arrival_times(sizes, sends, LinkModel())
    got = arrival_times(sizes, sends, LinkModel(loss=loss, seed=7))
    lost = np.array([a is None for a in got])
    np.testing.assert_array_equal(lost, np.random.default_rng(7).random(n) < loss)  # one draw per message, in order
    assert abs(lost.mean() - loss) < 3 * np.sqrt(loss * (1 - loss) / n)
    # the others arrive exactly as without loss: lost messages occupied the channel too
    np.testing.assert_allclose([a for a in got if a is not None], np.asarray(clean)[~lost])
    assert got == arrival_times(sizes, sends, LinkModel(loss=loss, seed=7))
    assert got != arrival_times(sizes, sends, LinkModel(loss=loss, seed=8))
    assert all(a is None for a in arrival_times(sizes[:50], sends[:50], LinkModel(loss=1.0)))


@pytest.mark.parametrize("field, value, flag", [
    ("rate_mbps", 0.0, "--link-mbps"), ("rate_mbps", -3.0, "--link-mbps"), ("rate_mbps", float("nan"), "--link-mbps"),
    ("rate_mbps", float("inf"), "--link-mbps"), ("delay_ms", -1.0, "--link-delay-ms"),
    ("delay_ms", float("nan"), "--link-delay-ms"), ("loss", 1.5, "--link-loss"), ("loss", -0.1, "--link-loss"),
    ("loss", float("nan"), "--link-loss"),
])
def test_bad_link_values_name_the_flag(field, value, flag):
    with pytest.raises(ValueError, match=f"^{flag} "):
        LinkModel(**{field: value})


def _item(key: str, size: int, sent_ns: int) -> Received:
    return Received(key, bytes(size), sent_ns)


class FakeClock:
    def __init__(self):
        self.ns = 0

    def __call__(self) -> int:
        return self.ns


def test_shaped_inbox_releases_in_arrival_order_at_the_modelled_times():
    clock = FakeClock()
    inbox = ShapedInbox(LinkModel(rate_mbps=27.0, delay_ms=2.0), clock_ns=clock)
    for key, size in (("a", 100_000), ("b", 10_000), ("c", 50_000)):  # all sent at t = 0
        inbox.put(_item(key, size, 0))
    # serialised: a 29.63 ms, b 2.96 ms more, c 14.81 ms more; each then 2 ms of delay
    expected_ns = [31_629_630, 34_592_593, 49_407_407]
    assert [i.recv_ns for i in inbox.in_flight()] == expected_ns
    released = []
    for now_ms in (0, 31, 32, 34, 35, 49, 50, 60):
        clock.ns = now_ms * 1_000_000
        while True:
            try:
                released.append((now_ms, inbox.get_nowait()))
            except queue.Empty:
                break
    assert [(t, i.key) for t, i in released] == [(32, "a"), (35, "b"), (50, "c")]
    assert [i.recv_ns for _, i in released] == expected_ns  # recv_ns is the modelled arrival
    assert inbox.in_flight() == [] and inbox.empty()
    clock.ns = 100_000_000
    assert inbox.earliest_arrival_ns() == 102_000_000  # idle channel: now + delay


def test_shaped_inbox_busy_channel_and_lost_items():
    clock = FakeClock()
    inbox = ShapedInbox(LinkModel(rate_mbps=8.0, loss=1.0), clock_ns=clock)  # 1 byte per microsecond
    inbox.put(_item("a", 50_000, 0))
    assert inbox.in_flight() == [] and [i.key for i in inbox.take_lost()] == ["a"] and inbox.take_lost() == []
    assert inbox.earliest_arrival_ns() == 50_000_000  # the lost message still holds the channel for 50 ms
    clock.ns = 60_000_000
    assert inbox.earliest_arrival_ns() == 60_000_000


def test_shaped_inbox_get_blocks_until_arrival_with_the_real_clock():
    inbox = ShapedInbox(LinkModel(rate_mbps=1000.0, delay_ms=80.0))
    start = time.time_ns()
    inbox.put(_item("a", 100, start))
    with pytest.raises(queue.Empty):
        inbox.get(timeout=0.01)  # still on the link
    item = inbox.get(timeout=5.0)
    assert item.key == "a" and time.time_ns() >= item.recv_ns >= start + 80_000_000


def _receiver_args(tmp_path, *extra: str) -> list[str]:
    return ["node", "receiver", "--data", str(tmp_path), "--scenario", "s", "--cav", "1", "--trust", str(tmp_path),
            "--out", str(tmp_path / "run"), *extra]


def test_link_flags_are_off_by_default_and_fill_the_others_with_defaults(tmp_path):
    assert _link(build_parser().parse_args(_receiver_args(tmp_path))) is None
    link = _link(build_parser().parse_args(_receiver_args(tmp_path, "--link-delay-ms", "20")))
    assert link == LinkModel(rate_mbps=27.0, delay_ms=20.0, loss=0.0)
    link = _link(build_parser().parse_args(_receiver_args(tmp_path, "--link-mbps", "6", "--link-loss", "0.05")))
    assert link == LinkModel(rate_mbps=6.0, delay_ms=0.0, loss=0.05)


@pytest.mark.parametrize("flag, value", [("--link-mbps", "0"), ("--link-delay-ms", "-5"), ("--link-loss", "2")])
def test_bad_link_flag_is_one_line_exit_2_before_anything_loads(tmp_path, capsys, monkeypatch, flag, value):
    def opened(*args, **kwargs):
        raise AssertionError("a bad flag must fail before the detector loads or a Zenoh session opens")
    monkeypatch.setattr(nodes, "load_detector", opened)
    monkeypatch.setattr(nodes, "Transport", opened)
    assert main(_receiver_args(tmp_path, flag, value)) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"coff node: error: {flag} {float(value)}"), lines
