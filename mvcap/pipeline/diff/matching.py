"""Topic matching: which messages of the two files pair up, found in two streaming passes.

Pass 1 (:func:`_scan_files`) indexes each file per topic (counts, log-time range, frame intervals) and picks
the matching mode of every topic (``frame``, ``log_time`` or ``order``). Pass 2 (:class:`_Pairing`) reads
both files side by side, pairs messages by key, hands every pair to the topic's
:class:`~mvcap.pipeline.diff.comparison._TopicComparison`, and releases an unmatched message as soon as the
other file can no longer produce its partner.
"""

from __future__ import annotations

import bisect
import hashlib
import heapq
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

from google.protobuf.message import Message as ProtobufMessage

from mvcap.formats.mcap_io import McapFormatError, McapReader
from mvcap.pipeline.diff.comparison import _KeyTally, _TopicComparison
from mvcap.pipeline.diff.trees import _ProtobufConverter
from mvcap.progress import progress

# A topic whose frames are not increasing keeps frame intervals only up to this many (then min/max only).
_MAX_FRAME_INTERVALS = 1_000_000


@dataclass
class _TopicScan:
    """One file's view of one topic after the first pass."""

    count: int = 0
    schema_sha256: str | None = None  # of the schema of the first message
    all_frames: bool = True  # every message is a JSON object with an integer "frame"
    frames_increasing: bool = True  # frame numbers never decrease in log-time order
    frame_min: int | None = None
    frame_max: int | None = None
    last_frame: int | None = None
    interval_starts: list[int] = field(default_factory=list)  # contiguous runs of frames, while increasing
    interval_ends: list[int] = field(default_factory=list)
    time_min: int | None = None
    time_max: int | None = None

    def add(self, log_time: int, frame: int | None) -> None:
        self.count += 1
        if self.time_min is None:
            self.time_min = log_time
        self.time_max = log_time
        if frame is None:
            self.all_frames = False
        if not self.all_frames:
            return
        self.frame_min = frame if self.frame_min is None else min(self.frame_min, frame)
        self.frame_max = frame if self.frame_max is None else max(self.frame_max, frame)
        if self.last_frame is not None and frame < self.last_frame:
            self._stop_intervals()
        self.last_frame = frame
        if not self.frames_increasing:
            return
        if self.interval_ends and frame <= self.interval_ends[-1] + 1:
            self.interval_ends[-1] = frame
        elif len(self.interval_starts) < _MAX_FRAME_INTERVALS:
            self.interval_starts.append(frame)
            self.interval_ends.append(frame)
        else:  # too fragmented to index: fall back to the frame range
            self._stop_intervals()

    def _stop_intervals(self) -> None:
        self.frames_increasing = False
        self.interval_starts = []
        self.interval_ends = []

    def may_have_frame(self, frame: int) -> bool:
        """False when this file certainly has no message with ``frame`` on the topic."""
        if self.frame_min is None or self.frame_max is None or not self.frame_min <= frame <= self.frame_max:
            return False
        if not self.interval_starts:
            return True
        position = bisect.bisect_right(self.interval_starts, frame) - 1
        return position >= 0 and frame <= self.interval_ends[position]

    def may_have_time(self, log_time: int) -> bool:
        """False when ``log_time`` is outside this file's log-time range on the topic."""
        return self.time_min is not None and self.time_max is not None and self.time_min <= log_time <= self.time_max


def _frame_of(message: Any) -> int | None:
    if isinstance(message, dict):
        frame = message.get("frame")
        if type(frame) is int:
            return frame
    return None


@dataclass
class _TopicPlan:
    topic: str
    match: str
    scans: tuple[_TopicScan, _TopicScan]

    @property
    def increasing(self) -> bool:
        """Keys never decrease in either file's log-time order (so except for frames that go backwards)."""
        return self.match != "frame" or all(scan.frames_increasing for scan in self.scans)


def _matching_mode(scan_a: _TopicScan, scan_b: _TopicScan, common_log_times: int) -> str:
    present = [scan for scan in (scan_a, scan_b) if scan.count]
    if not present:
        return "none"
    if all(scan.all_frames for scan in present):
        return "frame"
    if len(present) == 1 or 2 * common_log_times >= min(scan_a.count, scan_b.count):
        return "log_time"
    return "order"


def _scan_files(readers: tuple[McapReader, McapReader], topics: list[str]) -> dict[str, _TopicPlan]:
    """First pass: per-topic scans of both files and the matching mode of every topic."""
    scans = {topic: (_TopicScan(), _TopicScan()) for topic in topics}
    common = dict.fromkeys(topics, 0)
    # Per topic: the log time being counted and how many messages of A and of B carry it.
    at_time = {topic: [-1, 0, 0] for topic in topics}

    def stream(side: int) -> Iterator[tuple[int, int, str]]:
        reader = readers[side]
        for schema, channel, message in reader.iter_raw(topics):
            scan = scans[channel.topic][side]
            if scan.count == 0:
                scan.schema_sha256 = hashlib.sha256(schema.data if schema is not None else b"").hexdigest()
            frame = None
            if channel.message_encoding == "json" and scan.all_frames:
                frame = _frame_of(reader.decode(schema, channel, message))
            scan.add(message.log_time, frame)
            yield message.log_time, side, channel.topic

    selected = set(topics)
    total = sum(info.message_count for reader in readers for info in reader.channels() if info.topic in selected)
    # Both streams are in log-time order, so equal log times of a topic meet in the merged stream.
    merged = heapq.merge(stream(0), stream(1), key=lambda item: item[0])
    for log_time, side, topic in progress(merged, total, "diff: indexing"):
        state = at_time[topic]
        if state[0] != log_time:
            common[topic] += min(state[1], state[2])
            state[:] = [log_time, 0, 0]
        state[1 + side] += 1
    plans = {}
    for topic in topics:
        state = at_time[topic]
        common[topic] += min(state[1], state[2])
        plans[topic] = _TopicPlan(topic, _matching_mode(*scans[topic], common[topic]), scans[topic])
    return plans


_Key = tuple[int, int]  # (frame, log time or index; occurrence among equal values)


class _SideTopicState:
    """Key generation and held (not yet paired) messages of one topic in one file."""

    def __init__(self) -> None:
        self.seen = 0
        self.last_key: _Key | None = None
        self.occurrences: dict[int, int] = {}  # frame -> messages so far, for frames that go backwards
        self.held: dict[_Key, tuple[int, Any]] = {}  # key -> (label, tree), in arrival order
        self.unmatched = _KeyTally()


class _Pairing:
    """Second pass: read both files side by side, pair messages by key and compare the pairs."""

    def __init__(self, readers: tuple[McapReader, McapReader], plans: dict[str, _TopicPlan],
                 atol: Callable[[str], float], image_tolerance: float | None = None) -> None:
        self.readers = readers
        self.plans = plans
        self.states = {topic: (_SideTopicState(), _SideTopicState()) for topic in plans}
        self.comparisons = {topic: _TopicComparison(atol(topic), image_tolerance) for topic in plans}
        self.held_count = [0, 0]
        self.peak_held = 0  # most messages held at once, both files together
        self.last_time = [-1, -1]
        # Held messages of log_time topics, oldest first, so that they can be released by time.
        self.held_by_time: list[list[tuple[int, str, _Key]]] = [[], []]
        self.time_cursor = [0, 0]
        self.converter = _ProtobufConverter(keep_images=image_tolerance is not None)

    def _messages(self, side: int) -> Iterator[tuple[int, str, Any]]:
        reader = self.readers[side]
        for schema, channel, message in reader.iter_raw(list(self.plans)):
            decoded = reader.decode(schema, channel, message)
            if isinstance(decoded, ProtobufMessage):
                decoded = self.converter.convert(decoded)
            yield message.log_time, channel.topic, decoded

    def run(self) -> None:
        """Pair and compare every message; whatever is still held at the end is unmatched."""
        streams = (self._messages(0), self._messages(1))
        heads = [next(streams[0], None), next(streams[1], None)]
        total = sum(scan.count for plan in self.plans.values() for scan in plan.scans)

        def steps() -> Iterator[None]:
            while heads[0] is not None or heads[1] is not None:
                if heads[0] is None:
                    side = 1
                elif heads[1] is None:
                    side = 0
                else:
                    # Advance the file holding fewer unmatched messages (it is behind); on a tie the earlier.
                    side = int((self.held_count[1], heads[1][0]) < (self.held_count[0], heads[0][0]))
                log_time, topic, tree = heads[side]
                heads[side] = next(streams[side], None)
                self._arrive(side, log_time, topic, tree)
                yield None

        for _ in progress(steps(), total, "diff: comparing"):
            pass
        for states in self.states.values():
            for side, state in enumerate(states):
                for label, _ in state.held.values():
                    state.unmatched.add(label)
                self.held_count[side] -= len(state.held)
                state.held.clear()

    def _key(self, side: int, plan: _TopicPlan, state: _SideTopicState, log_time: int, tree: Any) -> _Key:
        if plan.match == "order":
            return state.seen, 0
        if plan.match == "frame":
            value = _frame_of(tree)
            if value is None:
                raise McapFormatError(
                    f"{self.readers[side].path}: topic {plan.topic!r} changed while it was being compared"
                )
        else:
            value = log_time
        if plan.increasing:
            last = state.last_key
            return value, (last[1] + 1 if last is not None and last[0] == value else 0)
        occurrence = state.occurrences.get(value, 0)
        state.occurrences[value] = occurrence + 1
        return value, occurrence

    def _cannot_match(self, plan: _TopicPlan, other: int, other_state: _SideTopicState, key: _Key) -> bool:
        """True when the other file will not produce ``key`` on this topic (given it does not hold it)."""
        other_scan = plan.scans[other]
        if other_state.seen >= other_scan.count:
            return True
        if plan.match == "frame" and not other_scan.may_have_frame(key[0]):
            return True
        if plan.match == "log_time" and (self.last_time[other] > key[0] or not other_scan.may_have_time(key[0])):
            return True
        if plan.match == "order" and key[0] >= other_scan.count:
            return True
        return plan.increasing and other_state.last_key is not None and other_state.last_key > key

    def _release(self, side: int, topic: str, key: _Key) -> None:
        state = self.states[topic][side]
        entry = state.held.pop(key, None)
        if entry is not None:
            state.unmatched.add(entry[0])
            self.held_count[side] -= 1

    def _arrive(self, side: int, log_time: int, topic: str, tree: Any) -> None:
        other = 1 - side
        plan = self.plans[topic]
        state, other_state = self.states[topic][side], self.states[topic][other]
        key = self._key(side, plan, state, log_time, tree)
        label = key[0]
        state.seen += 1
        state.last_key = key
        self.last_time[side] = log_time
        partner = other_state.held.pop(key, None)
        if partner is not None:
            self.held_count[other] -= 1
            a, b = (tree, partner[1]) if side == 0 else (partner[1], tree)
            self.comparisons[topic].compare(label, a, b)
        elif self._cannot_match(plan, other, other_state, key):
            state.unmatched.add(label)
        else:
            state.held[key] = (label, tree)
            self.held_count[side] += 1
            self.peak_held = max(self.peak_held, self.held_count[0] + self.held_count[1])
            if plan.match == "log_time":
                self.held_by_time[side].append((log_time, topic, key))
        # This file has now passed ``key`` on the topic, and ``log_time`` on every topic: what the other
        # file holds below them can no longer be paired.
        if plan.increasing:
            while other_state.held:
                oldest = next(iter(other_state.held))
                if oldest >= key:
                    break
                self._release(other, topic, oldest)
        queue, cursor = self.held_by_time[other], self.time_cursor[other]
        while cursor < len(queue) and queue[cursor][0] < log_time:
            _, held_topic, held_key = queue[cursor]
            self._release(other, held_topic, held_key)
            cursor += 1
        if cursor > 1024 and 2 * cursor > len(queue):  # forget the released prefix now and then
            del queue[:cursor]
            cursor = 0
        self.time_cursor[other] = cursor


