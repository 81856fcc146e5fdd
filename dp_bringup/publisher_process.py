"""The composed node's monitoring topics published from a child process (``chain.publisher: process``).

The loop thread of ``composed_node`` answers each sample; what it answered is published for
monitoring and recording afterwards.  Inline, the rclpy ``publish`` calls cost that thread
about 45 % of its CPU (py-spy, pendubot dry run), which beside CPU-bound processes is time the
scheduler can preempt it in.  Here the loop only encodes each ``Sample`` into plain Python
values, pickles a batch and writes it to a non-blocking pipe.  A child process (``python -m
dp_bringup.publisher_process``, started before the booking) reads the pipe and publishes the
same topics with the same QoS.  Decision 0041 has the measurements.

Monitoring never blocks the loop.  A frame is written in one ``os.write`` of at most
``PIPE_BUF`` bytes, which a Linux pipe writes whole or not at all.  When the pipe is full the
frame is dropped and counted.  A frame too large for one write (a long adaptation record) is
handed back to the caller, which publishes it inline.  The child exits when the pipe closes,
after publishing everything it read.
"""

from __future__ import annotations

import argparse
import contextlib
import fcntl
import json
import os
import pickle
import select
import struct
import subprocess
import sys
import time
from typing import Any

from dp_msgs_py import (
    arrays_to_joint_state,
    command_to_joint_state,
    diagnostics_to_msg,
    json_msg,
    ns_to_time,
    qos,
    topics,
)

from .control_chain import Sample, diagnostics_values

#: A pipe write of at most this many bytes is atomic (POSIX PIPE_BUF; 4096 on Linux).
FRAME_MAX = 4096
_HEADER = struct.Struct("<I")
#: Pipe capacity asked for (Linux lets an unprivileged process go up to pipe-max-size, 1 MiB):
#: about 5 s of samples, so a child preempted by the loop and its neighbours catches up later.
PIPE_BYTES = 1 << 20


def encode(s: Sample) -> tuple[Any, ...]:
    """``s`` as plain Python values (what the child needs to publish its messages)."""
    d = s.diagnostics
    values = diagnostics_values(s)
    trans = list(d.transitions) if d is not None else []
    adaptation = d.adaptation if d is not None else None
    model = d.model_message(s.stamp_ns * 1e-9) if d is not None else None
    return (int(s.stamp_ns), _pair(s.q_raw), _pair(s.dq_hw), _pair(s.tau_measured), _pair(s.q),
            _pair(s.dq), _pair(s.u), _pair(s.tau), values, trans, adaptation, model, s.supervisor_status)


def _pair(v: Any) -> tuple[float, float] | None:
    return None if v is None else (float(v[0]), float(v[1]))


def frame(samples: list[tuple[Any, ...]], timing_rows: list[list[float]]) -> bytes:
    """One pipe frame: a length header and the pickled (samples, timing rows)."""
    body = pickle.dumps((samples, timing_rows), protocol=pickle.HIGHEST_PROTOCOL)
    return _HEADER.pack(len(body)) + body


class PublisherProcess:
    """The parent's end: the child process and the pipe into it (``start`` makes one)."""

    def __init__(self, proc: subprocess.Popen, fd: int) -> None:
        self.proc = proc
        self._fd: int | None = fd
        self.frames = 0
        self.dropped = 0          # frames lost to a full pipe (the child fell behind)

    @classmethod
    def start(cls, domain_id: int, ready_timeout_s: float = 10.0,
              wait_for_subscribers_s: float = 2.0, nice: int = 0) -> PublisherProcess:
        """Spawn the child on ROS domain ``domain_id``; return once its publishers exist (and
        have met a subscriber, or ``wait_for_subscribers_s`` passed).  ``nice`` > 0 lowers the
        child's priority (no privilege needed).  Raises ``RuntimeError`` if it does not get
        ready within ``ready_timeout_s``."""
        r, w = os.pipe()
        ready_r, ready_w = os.pipe()
        argv = [sys.executable, "-m", "dp_bringup.publisher_process", "--fd", str(r),
                "--ready-fd", str(ready_w), "--domain-id", str(int(domain_id)),
                "--wait-for-subscribers", str(float(wait_for_subscribers_s)), "--nice", str(int(nice))]
        try:
            with contextlib.suppress(OSError):     # room for seconds of samples, not 64 KiB
                fcntl.fcntl(w, fcntl.F_SETPIPE_SZ, PIPE_BYTES)
            env = dict(os.environ)
            if env.get("ROS_AUTOMATIC_DISCOVERY_RANGE") == "OFF":   # OFF works inside one process only
                env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
            proc = subprocess.Popen(argv, pass_fds=(r, ready_w), stdin=subprocess.DEVNULL, env=env)
        finally:
            os.close(r)
            os.close(ready_w)
        try:
            got, _, _ = select.select([ready_r], [], [], ready_timeout_s)
            ok = bool(got) and os.read(ready_r, 1) == b"R"
        finally:
            os.close(ready_r)
        if not ok:
            proc.kill()
            proc.wait()
            os.close(w)
            raise RuntimeError(f"publisher process not ready within {ready_timeout_s:g} s "
                               f"(exit code {proc.poll()})")
        os.set_blocking(w, False)
        return cls(proc, w)

    def send(self, data: bytes) -> bool:
        """Write one ``frame``; False if it is too large for one atomic write (publish it
        yourself).  A full pipe drops the frame (counted in ``dropped``); never blocks."""
        if self._fd is None:
            raise RuntimeError("publisher process closed")
        if len(data) > FRAME_MAX:
            return False
        try:
            os.write(self._fd, data)
            self.frames += 1
        except BlockingIOError:
            self.dropped += 1
        return True

    def close(self, timeout_s: float = 5.0) -> int | None:
        """Close the pipe; the child publishes what it has read and exits.  Returns its exit code
        (None if it had to be killed after ``timeout_s``)."""
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None
        try:
            return self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            return None


# --------------------------------------------------------------------------- the child


def _read_exact(fd: int, n: int) -> bytes | None:
    buf = b""
    while len(buf) < n:
        chunk = os.read(fd, n - len(buf))
        if not chunk:
            return None
        buf += chunk
    return buf


class SamplePublishers:
    """The composed node's per-sample topics and how one encoded sample is published on them:
    the same code in the loop's process (``inline``, ``thread``) and in the child (``process``).
    Publishers passed in (the bridge node's own) are used; the others are created on ``node``."""

    def __init__(self, node: Any, js: Any = None, status: Any = None, timing: Any = None,
                 with_timing: bool = True) -> None:
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Float64MultiArray, String

        from dp_hardware_bridge.cloudpendulum_node import BRIDGE_TIMING, timing_message

        def pub(msg_type: Any, topic: str, profile: Any) -> Any:
            return node.create_publisher(msg_type, topic, profile)

        self.js = js or pub(JointState, topics.JOINT_STATES, qos.CONTROL)
        self.state = pub(JointState, topics.STATE, qos.CONTROL)
        self.nmpc = pub(JointState, topics.NMPC_COMMAND, qos.CONTROL)
        self.cmd = pub(JointState, topics.COMMAND, qos.CONTROL)
        self.diag = pub(Float64MultiArray, topics.NMPC_DIAGNOSTICS, qos.RELIABLE)
        self.mode = pub(String, topics.CONTROLLER_MODE, qos.RELIABLE)
        self.model = pub(String, topics.CONTROLLER_MODEL, qos.LATCHED)
        self.status = status or pub(String, topics.SAFETY_STATUS, qos.RELIABLE)
        self.timing = timing or (pub(Float64MultiArray, BRIDGE_TIMING, qos.RELIABLE) if with_timing else None)
        self.timing_msg = timing_message()
        self._String = String
        self._JointState = JointState

    def sample(self, e: tuple[Any, ...]) -> None:
        """Publish one ``encode``-d sample: ``/joint_states`` always; ``/state``, the commands and
        the diagnostics unless the estimator rejected it; mode, model and status on change."""
        stamp_ns, q_raw, dq_hw, tau_m, q, dq, u, tau, values, trans, adaptation, model, status = e
        stamp = ns_to_time(stamp_ns)
        js = self._JointState()
        js.header.stamp = stamp
        js.name = list(topics.JOINT_NAMES)
        js.position, js.velocity, js.effort = list(q_raw), list(dq_hw), list(tau_m)
        self.js.publish(js)
        if q is None:
            return                                   # rejected by the estimator: no /state
        self.state.publish(arrays_to_joint_state(stamp, q, dq, tau_m))
        self.nmpc.publish(command_to_joint_state(stamp, u))
        self.cmd.publish(command_to_joint_state(stamp, tau))
        if values is not None:
            self.diag.publish(diagnostics_to_msg(values))
            for tr in trans:
                self.mode.publish(self._String(data=json.dumps(tr)))
            if adaptation is not None:
                self.mode.publish(self._String(data=json.dumps({"adaptation": adaptation}, default=float)))
            if model is not None:
                self.model.publish(self._String(data=json.dumps(model)))
        if status is not None:
            self.status.publish(json_msg(status))

    def timing_row(self, row: list[float]) -> None:
        if self.timing is not None:
            self.timing_msg.data = row
            self.timing.publish(self.timing_msg)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="publish the composed node's monitoring topics from a pipe")
    ap.add_argument("--fd", type=int, required=True)
    ap.add_argument("--ready-fd", type=int, required=True)
    ap.add_argument("--domain-id", type=int, required=True)
    ap.add_argument("--wait-for-subscribers", type=float, default=2.0)
    ap.add_argument("--nice", type=int, default=0, help="added to this process's nice value")
    a = ap.parse_args(argv)
    if a.nice > 0:
        os.nice(a.nice)                             # before the work: the loop preempts it
    import rclpy

    rclpy.init(args=[], domain_id=a.domain_id)
    node = rclpy.create_node("composed_publisher")
    pubs = SamplePublishers(node)
    t_end = time.monotonic() + a.wait_for_subscribers
    while pubs.js.get_subscription_count() == 0 and time.monotonic() < t_end:
        time.sleep(0.01)
    os.write(a.ready_fd, b"R")
    os.close(a.ready_fd)
    try:
        while True:
            head = _read_exact(a.fd, _HEADER.size)
            if head is None:
                break
            body = _read_exact(a.fd, _HEADER.unpack(head)[0])
            if body is None:
                break
            samples, rows = pickle.loads(body)
            for e in samples:
                pubs.sample(e)
            for row in rows:
                pubs.timing_row(row)
    finally:
        # Reliable topics: give the subscribers a moment to take the last samples.
        time.sleep(0.2)
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


__all__ = ["FRAME_MAX", "PublisherProcess", "SamplePublishers", "encode", "frame", "main"]

if __name__ == "__main__":
    sys.exit(main())
