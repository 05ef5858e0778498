"""Our own frames echoed back are told from another sender's (issue 20, item 10): by a time window, not the
last 16 frames, and each echo accounts for one frame sent, so an identical frame from a second sender counts."""

from __future__ import annotations

import dataclasses

import can
from hypothesis import given, settings
from hypothesis import strategies as st

from motoekf.service.live_service import ECHO_WINDOW_S, EchoLedger


def test_an_echo_behind_a_burst_of_our_frames_is_ours():
    ledger = EchoLedger()
    ledger.sent(0x300, b"\x01", 0.0)
    for k in range(500):  # the former window forgot the first frame after 16 more
        ledger.sent(0x301, bytes([k % 256]), 0.00016 * k)
    assert ledger.echoed(0x300, b"\x01", 0.085)


def test_an_identical_frame_beside_our_echo_is_foreign():
    ledger = EchoLedger()
    ledger.sent(0x300, b"same", 1.0)
    assert ledger.echoed(0x300, b"same", 1.001)  # our echo
    assert not ledger.echoed(0x300, b"same", 1.002)  # a second sender with the same payload


def test_an_echo_after_the_window_is_foreign_and_the_ledger_is_bounded():
    ledger = EchoLedger()
    ledger.sent(0x300, b"x", 0.0)
    assert not ledger.echoed(0x300, b"x", ECHO_WINDOW_S + 0.01)
    for k in range(100_000):
        ledger.sent(0x300, k.to_bytes(4, "little"), 0.01 * k)
    assert len(ledger) <= ECHO_WINDOW_S / 0.01 + 1


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.booleans(), st.integers(0, 3), st.floats(0.0, 0.5)), max_size=200))
def test_echoes_never_outnumber_what_was_sent(events):
    """Whatever the order of sends and receptions (payloads from a small set, times advancing), the frames taken
    as ours never exceed the frames sent with that payload."""
    ledger = EchoLedger()
    t = 0.0
    sent: dict[int, int] = {}
    taken: dict[int, int] = {}
    for is_send, payload, dt in events:
        t += dt
        if is_send:
            ledger.sent(0x300, bytes([payload]), t)
            sent[payload] = sent.get(payload, 0) + 1
        elif ledger.echoed(0x300, bytes([payload]), t):
            taken[payload] = taken.get(payload, 0) + 1
    assert all(taken[p] <= sent.get(p, 0) for p in taken)


def test_the_service_counts_a_second_sender_with_our_payload(tmp_path):
    """The service's frame entry: after we sent an attitude frame, its echo (received, is_rx True, as interfaces
    that echo without marking do) is ours; the same payload once more is another sender's (ForeignOutputFrames)."""
    from motoekf.config import DEFAULT_CONFIG, load_config
    from motoekf.service.live_service import AttitudeService

    config = dataclasses.replace(load_config(DEFAULT_CONFIG), interface="slcan")  # echoes unmarked, may be
    service = AttitudeService(config, bus_factory=lambda c: None, clock=lambda: 10.0)
    frame_id = config.db.get_message_by_name("MOTOEKF_ATTITUDE").frame_id
    service._echoes.sent(frame_id, b"\x00" * 8, 10.0)
    echo = can.Message(arbitration_id=frame_id, data=b"\x00" * 8, is_extended_id=False, is_rx=True)
    service.handle_message(echo)
    assert service.counters.foreign_output_frames == 0
    service.handle_message(can.Message(arbitration_id=frame_id, data=b"\x00" * 8, is_extended_id=False, is_rx=True))
    assert service.counters.foreign_output_frames == 1


def test_on_an_interface_that_marks_its_echoes_an_unmarked_twin_frame_is_foreign():
    """python-can's virtual bus, told to receive_own_messages, marks our own frames is_rx False: a frame identical
    to ours but unmarked is a second sender's (two motoekf instances on one bus send identical payloads, counters in
    step)."""
    from motoekf.config import DEFAULT_CONFIG, load_config
    from motoekf.service.live_service import AttitudeService

    config = dataclasses.replace(load_config(DEFAULT_CONFIG), interface="virtual",
                                 bus_options={"receive_own_messages": True})
    service = AttitudeService(config, bus_factory=lambda c: None, clock=lambda: 10.0)
    frame_id = config.db.get_message_by_name("MOTOEKF_ATTITUDE").frame_id
    service._echoes.sent(frame_id, b"\x00" * 8, 10.0)
    service.handle_message(can.Message(arbitration_id=frame_id, data=b"\x00" * 8, is_extended_id=False, is_rx=False))
    assert service.counters.foreign_output_frames == 0  # marked: ours
    service.handle_message(can.Message(arbitration_id=frame_id, data=b"\x00" * 8, is_extended_id=False, is_rx=True))
    assert service.counters.foreign_output_frames == 1


def test_where_our_own_frames_never_come_back_every_frame_on_our_ids_is_foreign():
    """socketcan and virtual as the service opens them (receive_own_messages off) never hand back what it sent:
    frames on our output IDs are another sender's, is_rx False (socketcan: sent from this host) or not, even with
    our payload; with receive_own_messages set in bus.options, is_rx False is ours again."""
    from motoekf.config import DEFAULT_CONFIG, load_config
    from motoekf.service.live_service import OWN_NEVER, AttitudeService, own_echo_rule

    base = load_config(DEFAULT_CONFIG)
    for interface in ("socketcan", "virtual"):
        config = dataclasses.replace(base, interface=interface)
        assert own_echo_rule(config) == OWN_NEVER
        assert own_echo_rule(dataclasses.replace(config, bus_options={"receive_own_messages": True})) != OWN_NEVER
        service = AttitudeService(config, bus_factory=lambda c: None, clock=lambda: 10.0)
        frame_id = config.db.get_message_by_name("MOTOEKF_ATTITUDE").frame_id
        service._echoes.sent(frame_id, b"\x00" * 8, 10.0)
        for is_rx in (False, True):
            service.handle_message(can.Message(arbitration_id=frame_id, data=b"\x00" * 8, is_extended_id=False,
                                               is_rx=is_rx))
        assert service.counters.foreign_output_frames == 2, interface
    assert own_echo_rule(dataclasses.replace(base, interface="slcan")) != OWN_NEVER


def test_socketcan_told_to_receive_own_messages_takes_only_what_the_ledger_holds():
    """socketcan with receive_own_messages marks every frame from this host is_rx False, ours and a local twin's:
    one of ours sent, its echo is ours, the same payload once more (a second motoekf on this PC) foreign."""
    from motoekf.config import DEFAULT_CONFIG, load_config
    from motoekf.service.live_service import AttitudeService

    config = dataclasses.replace(load_config(DEFAULT_CONFIG), interface="socketcan",
                                 bus_options={"receive_own_messages": True})
    service = AttitudeService(config, bus_factory=lambda c: None, clock=lambda: 10.0)
    frame_id = config.db.get_message_by_name("MOTOEKF_ATTITUDE").frame_id
    service._echoes.sent(frame_id, b"\x00" * 8, 10.0)
    for expected in (0, 1):
        service.handle_message(can.Message(arbitration_id=frame_id, data=b"\x00" * 8, is_extended_id=False,
                                           is_rx=False))
        assert service.counters.foreign_output_frames == expected
