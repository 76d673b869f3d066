"""The daemon under hostile clients: every attack bounded in time and traffic, loopback only.

One daemon process (fake backends, a token, tight limits so that each attack is over in
seconds) serves the whole module. A well-behaved client, connected before any attack on a
socket the attack does not use, measures its capture latency just before the attack and
while the attack runs. After each attack:
  * the server's resident memory (VmRSS from /proc) is under 1.5 x its baseline plus the
    configured byte budgets,
  * the well-behaved client's median latency is within 2 x its baseline,
  * every valid request is still answered correctly (bytes compared with the backend's),
  * the server's stderr grew by a bounded amount.
"""
from __future__ import annotations

import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest

from gnc_client.client import SensorClient, TruthClient, parse_ready_line
from protocol import errors as E
from test_daemon_fakes import DOWN_WXYZ, Raw, make_backends

ROOT = Path(__file__).resolve().parents[2]
HERE = Path(__file__).resolve().parent
TOKEN = "hostile-suite-token"
MIB = 1024 * 1024
REQUEST_BUDGET = 16 * MIB
REPLY_BUDGET = 24 * MIB
LIMITS = dict(hello_timeout_s=1.0, frame_timeout_s=1.5, idle_timeout_s=3.0, send_timeout_s=2.0,
              max_connections=48, max_connections_per_peer=40, max_pending_hello=12,
              request_budget_bytes=REQUEST_BUDGET, reply_budget_bytes=REPLY_BUDGET,
              auth_failures=5, auth_window_s=2.0, auth_fail_delay_s=0.1)
MAX_FRAME = 12 * MIB
STDERR_PER_ATTACK = 256 * 1024  # bytes of log one attack may add (the log is rate-limited per event)

CHILD = """
import sys
sys.path.insert(0, {here!r})
from test_daemon_fakes import make_backends
from sensor_server.daemon import serve
from sensor_server.limits import ServerLimits
serve(make_backends(seed=4, camera_size=(256, 256)), base_port=0, token={token!r}, max_frame_bytes={max_frame},
      limits=ServerLimits(**{limits!r}))
"""
#: The big-frame server: an operator raised the request limit to 64 MiB (SPEC.md 8), with a
#: request budget for two such frames at once.
BIG_MAX_FRAME = 64 * MIB
BIG_LIMITS = {**LIMITS, "request_budget_bytes": 2 * BIG_MAX_FRAME + 8 * MIB}
BIG_FRAME = 60 * MIB


PROBER = f"""
import sys, time
import numpy as np
sys.path.insert(0, {str(HERE)!r})
from gnc_client.client import SensorClient
from test_daemon_fakes import DOWN_WXYZ
connect = lambda: SensorClient.connect("127.0.0.1", int(sys.argv[1]), "good", token={TOKEN!r}, timeout_s=10.0)
c = connect()
i = 0
for line in sys.stdin:
    raw = line.startswith("raw ")  # "raw N": every (start, duration) of N round trips
    line = line.split()[-1]
    try:
        c.capture(1, 0.5, [3.0, 4.0, 30.0], DOWN_WXYZ)
    except Exception:  # closed by the idle timeout between two measurements: a new connection
        c.close()
        c = connect()
    ts, starts = [], []
    for _ in range(int(line)):
        i += 1
        t = time.perf_counter()
        c.capture(10_000 + i, 0.5, [3.0, 4.0, 30.0], DOWN_WXYZ)
        ts.append(time.perf_counter() - t)
        starts.append(t)
    if raw:
        print(" ".join(f"{{a!r}},{{b!r}}" for a, b in zip(starts, ts)), flush=True)
    else:
        print(float(np.median(ts)), float(np.percentile(ts, 99)), float(np.max(ts)), flush=True)
"""


class Prober:
    """The well-behaved client, in its own process (so the attackers' threads never hold its GIL)."""

    def __init__(self, port: int):
        self.proc = subprocess.Popen([sys.executable, "-c", PROBER, str(port)], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, text=True, cwd=ROOT)

    def stats_s(self, n: int) -> tuple[float, float, float]:
        """(median, 99th percentile, max) of n capture round trips, s."""
        self.proc.stdin.write(f"{n}\n")
        self.proc.stdin.flush()
        med, p99, top = (float(x) for x in self.proc.stdout.readline().split())
        return med, p99, top

    def samples(self, n: int) -> list[tuple[float, float]]:
        """(start, duration) of n capture round trips, s (time.perf_counter: the same clock in every process)."""
        self.proc.stdin.write(f"raw {n}\n")
        self.proc.stdin.flush()
        return [tuple(float(x) for x in pair.split(",")) for pair in self.proc.stdout.readline().split()]

    def median_s(self, n: int) -> float:
        return self.stats_s(n)[0]

    def close(self) -> None:
        self.proc.stdin.close()
        self.proc.wait(10)


class Served:
    def __init__(self, max_frame: int = MAX_FRAME, limits: dict = LIMITS):
        child = CHILD.format(here=str(HERE), token=TOKEN, max_frame=max_frame, limits=limits)
        self.budgets = limits["request_budget_bytes"] + limits["reply_budget_bytes"]
        self.proc = subprocess.Popen([sys.executable, "-c", child], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     cwd=ROOT)
        self.addrs = parse_ready_line(self.proc.stdout.readline().decode())
        self.ports = {s: p for s, (_, p) in self.addrs.items()}
        self.stderr_bytes = 0
        self._reader = threading.Thread(target=self._drain, daemon=True)
        self._reader.start()
        self.backends = make_backends(seed=4, camera_size=(256, 256))

    def _drain(self) -> None:
        for line in self.proc.stderr:
            self.stderr_bytes += len(line)

    def rss_bytes(self) -> int:
        for line in Path(f"/proc/{self.proc.pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
        raise RuntimeError("no VmRSS")

    def stop(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


@pytest.fixture(scope="module")
def srv():
    yield from _served(Served())


@pytest.fixture(scope="module")
def big_srv():
    yield from _served(Served(BIG_MAX_FRAME, BIG_LIMITS))


def _served(s: Served):
    try:
        # warm up (first allocations, every code path once) before the baseline memory
        with SensorClient.connect("127.0.0.1", s.ports["camera"], "warm", token=TOKEN) as c:
            for i in range(20):
                c.capture(i, 0.1 * i, [1.0, 2.0, 40.0], DOWN_WXYZ)
        with TruthClient.connect("127.0.0.1", s.ports["truth"], "warm", token=TOKEN) as t:
            t.heights(np.zeros((1000, 2)))
            t.hazard_patch([0.0, 0.0], 64.0, 1.0)
        time.sleep(0.3)
        s.rss_base = s.rss_bytes()
        s.prober = Prober(s.ports["thermal"])
        s.prober.median_s(20)
        yield s
    finally:
        if hasattr(s, "prober"):
            s.prober.close()
        s.stop()


def check_correct(srv: Served) -> None:
    """Valid requests on fresh connections to every socket are answered with the backend's bytes."""
    b = srv.backends
    with SensorClient.connect("127.0.0.1", srv.ports["camera"], "check", token=TOKEN) as c:
        f = c.capture(77, 0.25, [5.0, 6.0, 35.0], DOWN_WXYZ)
    want = b["camera"].capture(0.25, np.array([5.0, 6.0, 35.0]), np.array(DOWN_WXYZ), 77)["data"]
    assert f.image.tobytes() == want.tobytes()
    with TruthClient.connect("127.0.0.1", srv.ports["truth"], "check", token=TOKEN) as t:
        assert t.heights([[1.0, 2.0]])[0] == -100.0
        assert t.hazard_patch([0.0, 0.0], 16.0, 1.0).mask.shape == (16, 16)
    with SensorClient.connect("127.0.0.1", srv.ports["thermal"], "check", token=TOKEN) as c:
        f = c.capture(78, 0.5, [3.0, 4.0, 30.0], DOWN_WXYZ)
    want = b["thermal"].capture(0.5, np.array([3.0, 4.0, 30.0]), np.array(DOWN_WXYZ), 78)["data"]
    assert f.image.tobytes() == want.tobytes()


def run_attack(srv: Served, attack, samples: int = 200, settle_s: float = 0.0, check_median: bool = True) -> dict:
    """Baseline latency, then the attack (a callable that starts its threads and returns a stop
    function) with latency and memory measured while it runs, then the checks.

    The machine is shared, so its load can change within a test: the baseline is the larger of
    the medians measured just before and just after the attack, and the attack's median the
    smallest of up to four rounds while it holds (a burst of other work on the machine does not
    fail the test; a server that is slowed for the whole attack does).
    """
    before = srv.prober.median_s(samples)
    err0 = srv.stderr_bytes
    stop = attack(srv)
    rounds = []
    try:
        for _ in range(4):
            rounds.append(srv.prober.median_s(samples))
            if min(rounds) <= 2.0 * before + 0.001:
                break
        rss_during = srv.rss_bytes()
    finally:
        result = stop()
    rss_after = srv.rss_bytes()
    during = min(rounds)
    base = before if during <= 2.0 * before + 0.001 else max(before, srv.prober.median_s(samples))
    limit = 1.5 * srv.rss_base + srv.budgets
    assert max(rss_during, rss_after) < limit, (rss_during, rss_after, srv.rss_base)
    # 2x the baseline median; 1 ms of slack for the scheduler of a shared 2-core machine
    assert during <= 2.0 * base + 0.001 or not check_median, (rounds, before, base)
    time.sleep(settle_s)
    check_correct(srv)
    time.sleep(0.2)
    assert srv.stderr_bytes - err0 < STDERR_PER_ATTACK, srv.stderr_bytes - err0
    out = {"base_ms": 1e3 * base, "during_ms": 1e3 * during, "rss_base_mib": srv.rss_base / MIB,
           "rss_during_mib": rss_during / MIB, "rss_after_mib": rss_after / MIB,
           "stderr_bytes": srv.stderr_bytes - err0, **(result or {})}
    print({k: round(v, 3) if isinstance(v, float) else v for k, v in out.items()})
    return out


def frame(obj) -> bytes:
    payload = msgpack.packb(obj, use_bin_type=True)
    return struct.pack(">I", len(payload)) + payload


def hello_obj(token=TOKEN):
    return {"op": "hello", "protocol": 1, "client": "attacker", "token": token}


def read_error(sock: socket.socket, timeout_s: float = 5.0) -> dict | None:
    """The next frame as a dict (an error, usually), or None on EOF/reset."""
    sock.settimeout(timeout_s)
    buf = b""
    try:
        while len(buf) < 4:
            chunk = sock.recv(4 - len(buf))
            if not chunk:
                return None
            buf += chunk
        (n,) = struct.unpack(">I", buf)
        body = b""
        while len(body) < n:
            chunk = sock.recv(n - len(body))
            if not chunk:
                return None
            body += chunk
    except (ConnectionResetError, socket.timeout):
        return None
    return msgpack.unpackb(body, raw=False)


def connect(port: int) -> socket.socket:
    s = socket.create_connection(("127.0.0.1", port), timeout=5.0)
    s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    return s


def authed(port: int) -> socket.socket:
    s = connect(port)
    s.sendall(frame(hello_obj()))
    assert read_error(s)["op"] == "hello"
    return s


def in_threads(fns) -> tuple[list, threading.Event]:
    stop = threading.Event()
    threads = [threading.Thread(target=f, args=(stop,), daemon=True) for f in fns]
    for t in threads:
        t.start()
    return threads, stop


# ---------------------------------------------------------------- the attacks
def test_slow_loris_before_and_after_hello(srv):
    outcome = {"hello": [], "frame": []}

    def attack(s):
        def before_hello(stop):
            sock = connect(s.ports["camera"])
            data = frame(hello_obj())
            for i in range(len(data)):  # one byte every 0.3 s: never done within the hello timeout
                if stop.is_set():
                    break
                try:
                    sock.sendall(data[i:i + 1])
                except OSError:
                    break
                time.sleep(0.3)
                if i == 5:
                    outcome["hello"].append(read_error(sock, 3.0))
                    break
            sock.close()

        def after_hello(stop):
            sock = authed(s.ports["camera"])
            body = frame({"op": "capture", "id": 1, "t_s": 0.0, "position_m": [0, 0, 10], "attitude_wxyz": list(DOWN_WXYZ)})
            try:
                for i in range(len(body)):
                    if stop.is_set():
                        break
                    sock.sendall(body[i:i + 1])
                    time.sleep(0.25)
                    if i == 8:
                        break
                outcome["frame"].append(read_error(sock, 3.0))
            except OSError:
                outcome["frame"].append(None)
            sock.close()

        threads, stop = in_threads([before_hello] * 6 + [after_hello] * 6)  # 12: max_pending_hello

        def finish():
            for t in threads:
                t.join(10)
            stop.set()

        return finish

    run_attack(srv, attack)
    assert len(outcome["hello"]) == 6 and len(outcome["frame"]) == 6
    for reply in outcome["hello"]:
        assert reply["code"] == E.TIMEOUT and "no hello accepted within 1 s" in reply["message"]
    for reply in outcome["frame"]:
        assert reply["code"] == E.TIMEOUT and "frame not completed within 1.5 s" in reply["message"]


def test_half_frames_are_bounded_by_the_request_budget_and_time_out(srv):
    outcome = []

    def attack(s):
        def half(stop):
            sock = authed(s.ports["camera"])
            n = 8 * MIB
            try:
                sock.sendall(struct.pack(">I", n) + bytes(n - MIB))  # 7 of 8 MiB, then nothing
            except OSError:
                pass
            outcome.append(read_error(sock, 5.0))
            sock.close()

        threads, stop = in_threads([half] * 6)

        def finish():
            for t in threads:
                t.join(10)
            return {}

        time.sleep(0.3)
        return finish

    run_attack(srv, attack)
    codes = sorted(r["code"] for r in outcome if r)
    assert len(codes) == 6, outcome
    # two frames fit the 16 MiB budget and time out; the others are refused at once
    assert codes.count(E.TIMEOUT) == 2 and codes.count(E.OVERLOADED) == 4, codes


def test_idle_flood_past_the_connection_limit(srv):
    outcome = {"refused": [], "held": []}

    def attack(s):
        socks = []
        # unauthenticated idlers: beyond max_pending_hello they are refused at once
        for _ in range(30):
            sk = connect(s.ports["camera"])
            socks.append(sk)
        # authenticated idlers on the truth socket: beyond the per-peer cap refused too
        for _ in range(50):
            try:
                socks.append(authed(s.ports["truth"]))
            except (AssertionError, TypeError):
                outcome["refused"].append("truth")

        def finish():
            for sk in socks:
                r = read_error(sk, 6.0)
                (outcome["held"] if r and r["code"] == E.TIMEOUT else outcome["refused"]).append(r and r["code"])
                sk.close()
            return {}

        return finish

    run_attack(srv, attack)
    # 12 of the 30 silent ones waited for their hello timeout, the rest were refused (overloaded);
    # 40 idle truth connections were held until the idle timeout, 10 refused
    assert outcome["held"].count(E.TIMEOUT) == 12 + 40, outcome
    assert outcome["refused"].count(E.OVERLOADED) == 18 and outcome["refused"].count("truth") == 10, outcome


def test_unread_large_replies_are_bounded_by_the_reply_budget(srv):
    outcome = []

    def attack(s):
        socks = []
        for i in range(6):
            sk = authed(s.ports["truth"])
            # 1024 x 1024 cells: about 9 MiB of reply each; the client never reads it
            sk.sendall(frame({"op": "hazard_patch", "id": i, "centre_m": [0.0, 0.0], "size_m": 1024.0, "cell_m": 1.0}))
            socks.append(sk)
        time.sleep(0.5)

        def finish():
            for sk in socks:
                r = read_error(sk, 1.0)
                outcome.append(r["op"] if r and r["op"] != "error" else (r and r["code"]))
                sk.close()
            return {}

        return finish

    run_attack(srv, attack)
    # the budget (24 MiB) holds two such replies; the others were refused with busy
    assert outcome.count("hazard_patch") + outcome.count(None) == 2 and outcome.count(E.BUSY) == 4, outcome


def test_huge_decodes_are_off_the_io_loop_and_bounded(srv):
    outcome = []

    def attack(s):
        def heights(stop):
            sk = authed(s.ports["truth"])
            xy = np.zeros((2**18, 2), np.float32).tobytes()  # 2 MiB, the most one request may carry
            for i in range(3):
                sk.sendall(frame({"op": "heights", "id": i, "xy_m": xy}))
                r = read_error(sk, 10.0)
                outcome.append(r["op"] if r["op"] != "error" else r["code"])
            sk.close()

        def long_array(stop):
            sk = authed(s.ports["truth"])
            sk.sendall(frame({"op": "scene", "id": 1, "junk": [0] * (4 * 2**20)}))  # 4 M items in 4 MiB
            r = read_error(sk, 10.0)
            outcome.append(r["code"])
            sk.close()

        def too_many_points(stop):
            sk = authed(s.ports["truth"])
            sk.sendall(frame({"op": "heights", "id": 9, "xy_m": bytes(8 * (2**18 + 1))}))
            r = read_error(sk, 10.0)
            outcome.append(r["code"])
            sk.close()

        threads, stop = in_threads([heights, heights, long_array, too_many_points])

        def finish():
            for t in threads:
                t.join(30)
            return {}

        return finish

    run_attack(srv, attack, samples=200)
    # each heights request is answered, or refused for now when the reply budget is spent
    assert len(outcome) == 8 and outcome.count(E.DECODE_ERROR) == 1 and outcome.count(E.BAD_FIELD) == 1, outcome
    assert outcome.count("heights") >= 3 and outcome.count("heights") + outcome.count(E.BUSY) == 6, outcome


def large_frame_attack(s: Served, frame_bytes: int, min_frames: int) -> dict:
    """Two clients keep sending capture frames of frame_bytes (a large unknown bin field) on the
    camera socket, each a tenth of a second after its last reply, while the well-behaved client
    keeps capturing on the thermal socket. Returns, in s: the baseline's median and 99th
    percentile (1000 round trips just before), the 99th percentile during the attack, and for
    each large frame (from its first byte sent to its reply) the slowest of the well-behaved
    client's round trips that overlapped it; `frame_delay` is the median of those over the frames
    (each frame's own stall, unlike a percentile, which depends on how many frames fell into
    the window)."""
    spans: list[tuple[float, float]] = []  # (first byte sent, reply read) of each large frame
    sent = []

    def attack(s):
        def big(stop):
            sk = authed(s.ports["camera"])
            junk = bytes(frame_bytes - 200)
            data = frame({"op": "capture", "id": 1, "t_s": 0.0, "position_m": [0.0, 0.0, 30.0],
                          "attitude_wxyz": list(DOWN_WXYZ), "junk": junk})
            del junk
            i = 0
            while not stop.is_set():
                t0 = time.perf_counter()
                sk.sendall(data)
                reply = read_error(sk, 10.0)
                if reply is None or reply["op"] != "frame":
                    sent.append(reply)
                    break
                spans.append((t0, time.perf_counter()))
                i += 1
                stop.wait(0.1)  # spaced: what is measured is the delay one frame causes, not a flood's load
            sent.append(i)
            sk.close()

        threads, stop = in_threads([big, big])
        time.sleep(0.2)

        def finish():
            stop.set()
            for t in threads:
                t.join(20)
            return {}

        return finish

    samples: list[tuple[float, float]] = []
    base: list[float] = []

    def attack_and_sample(s):
        base.extend(d for _, d in s.prober.samples(1000))
        finish = attack(s)
        n0, end = len(spans), time.monotonic() + 30.0
        while len(spans) - n0 < min_frames and time.monotonic() < end:
            samples.extend(s.prober.samples(500))
        return finish

    # Large frames must be read and decoded, which takes the cores' time; what is checked here
    # is that no reply waits behind one (the median is checked by the heights attack).
    run_attack(s, attack_and_sample, check_median=False)
    assert all(isinstance(n, int) for n in sent) and sum(sent) >= min_frames, sent
    t_lo, t_hi = samples[0][0], samples[-1][0] + samples[-1][1]
    worst = [max((d for t, d in samples if t < b and t + d > a), default=0.0)
             for a, b in spans if a >= t_lo and b <= t_hi]
    assert len(worst) >= min_frames // 2, (len(worst), len(spans))
    out = {"base_median": float(np.median(base)), "base_p99": float(np.percentile(base, 99)),
           "p99": float(np.percentile([d for _, d in samples], 99)), "frame_delay": float(np.median(worst)),
           "frames": len(worst)}
    print({"frame_mib": frame_bytes / MIB, **{k: round(1e3 * v, 2) if isinstance(v, float) else v
                                             for k, v in out.items()}, "worst_ms": sorted(round(1e3 * w, 1) for w in worst)})
    return out


def test_a_large_frame_does_not_stall_another_socket(srv):
    """7 MiB frames (two fit the 16 MiB request budget): the well-behaved client's slowest 1 %
    of replies are delayed by less than 50 ms (the baseline's own 99th percentile, measured just
    before, carries the machine's other load)."""
    st = large_frame_attack(srv, 7 * MIB, min_frames=8)
    assert st["p99"] < st["base_p99"] + 0.050, st
    assert st["frame_delay"] < st["base_p99"] + FRAME_DELAY_SLACK_S, st


def test_a_very_large_frame_does_not_stall_another_socket(big_srv):
    """60 MiB frames on a server whose request limit was raised to 64 MiB: receiving one into
    its buffer and decoding it never holds the interpreter for long (SPEC.md 8.2), so the
    typical frame delays the other socket's replies by less than FRAME_DELAY_SLACK_S beyond
    its baseline's 99th percentile, and the slowest 1 % by less than 50 ms."""
    st = large_frame_attack(big_srv, BIG_FRAME, min_frames=8)
    assert st["p99"] < st["base_p99"] + 0.050, st
    assert st["frame_delay"] < st["base_p99"] + FRAME_DELAY_SLACK_S, st


#: A 60 MiB frame copied or zeroed in one step under the GIL (a bytearray of its size, msgpack
#: building the bin) held the other sockets for 20 ms or more per step, 70-100 ms per frame in all.
FRAME_DELAY_SLACK_S = 0.030


def test_pre_auth_spam_is_closed_after_one_error(srv):
    outcome = []

    def attack(s):
        def spam(stop):
            sk = connect(s.ports["camera"])
            junk = b"".join(frame({"op": "capture", "id": i, "t_s": 0.0}) for i in range(200))
            try:
                sk.sendall(junk)
            except OSError:
                pass
            replies = []
            while (r := read_error(sk, 3.0)) is not None:
                replies.append(r["code"])
            outcome.append(replies)
            sk.close()

        threads, stop = in_threads([spam] * 10)

        def finish():
            for t in threads:
                t.join(10)
            return {}

        return finish

    run_attack(srv, attack)
    assert outcome == [[E.HELLO_REQUIRED]] * 10, outcome


def test_wrong_token_flood_is_throttled_and_locked_out(srv):
    counts = {"evaluated": 0, "locked": 0}

    def attack(s):
        def flood(stop):
            t_end = time.monotonic() + 3.0
            while time.monotonic() < t_end:
                try:
                    sk = connect(s.ports["camera"])
                    sk.sendall(frame(hello_obj("wrong-token")))
                    r = read_error(sk, 3.0)
                    sk.close()
                except OSError:
                    continue
                if r is None:
                    continue
                assert r["code"] == E.UNAUTHORIZED
                counts["locked" if "failed hellos from" in r["message"] else "evaluated"] += 1

        threads, stop = in_threads([flood] * 4)

        def finish():
            for t in threads:
                t.join(10)
            return {}

        return finish

    run_attack(srv, attack, settle_s=LIMITS["auth_window_s"] + 0.2)  # 127.0.0.1 is locked out meanwhile
    # 5 failures per 2 s window at most (plus the ones in flight when the lockout began),
    # against the thousand or more a second an unthrottled server answers
    assert 5 <= counts["evaluated"] <= 5 * (3.0 / 2.0 + 1) + 4, counts
    assert counts["locked"] > 10, counts
    with SensorClient.connect("127.0.0.1", srv.ports["camera"], "after-lockout", token=TOKEN) as c:
        assert c.capture(5, 0.0, [0.0, 0.0, 20.0], DOWN_WXYZ).image.shape == (256, 256)


def test_an_over_limit_frame_reads_frame_too_large_not_a_reset(srv):
    sk = authed(srv.ports["lidar"])
    sk.sendall(struct.pack(">I", MAX_FRAME + 1))
    sent = 0
    try:
        for _ in range(16):  # the client is still sending the body when the server refuses it
            sk.sendall(bytes(256 * 1024))
            sent += 256 * 1024
    except OSError:
        pass
    r = read_error(sk, 5.0)
    assert r is not None and r["code"] == E.FRAME_TOO_LARGE and str(MAX_FRAME) in r["message"], r
    assert read_error(sk, 5.0) is None  # then an orderly close
    sk.close()


def test_a_low_descriptor_limit_shrinks_the_caps_instead_of_running_out():
    """With 96 descriptors the four sockets cannot hold 256 connections each: the daemon lowers
    max_connections to fit (logged once), refuses the rest of a flood with `overloaded`, and
    never reaches EMFILE (no accept tracebacks)."""
    child = f"""
import resource, sys
resource.setrlimit(resource.RLIMIT_NOFILE, (96, 96))
sys.path.insert(0, {str(HERE)!r})
from test_daemon_fakes import make_backends
from sensor_server.daemon import serve
serve(make_backends(seed=4), base_port=0)
"""
    proc = subprocess.Popen([sys.executable, "-c", child], stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=ROOT)
    try:
        ports = {s: p for s, (_, p) in parse_ready_line(proc.stdout.readline().decode()).items()}
        socks, codes = [], []
        for _ in range(40):
            sk = connect(ports["camera"])
            sk.sendall(frame({"op": "hello", "protocol": 1, "client": "flood"}))
            socks.append(sk)
        for sk in socks:
            r = read_error(sk, 5.0)
            codes.append(r["op"] if r["op"] != "error" else r["code"])
        for sk in socks:
            sk.close()
        # (96 - 64 reserved) // 4 sockets = 8 connections per socket
        assert codes.count("hello") == 8 and codes.count(E.OVERLOADED) == 32, codes
        with SensorClient.connect("127.0.0.1", ports["thermal"], "after-flood") as c:
            assert c.capture(1, 0.0, [0.0, 0.0, 20.0], DOWN_WXYZ).image.shape == (16, 20)
    finally:
        proc.terminate()
        proc.wait(10)
    err = proc.stderr.read().decode()
    assert "Traceback" not in err and err.count('"event": "limits"') == 1, err[-2000:]
    assert "max_connections is now 8" in err
