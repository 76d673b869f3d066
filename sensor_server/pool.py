"""A pool of worker processes that compute the daemon's replies (`serve --workers N`, N >= 2).

Each worker process builds its own backends with the daemon's factory (the scene's
terrain, renderers and Lidar: one GL context per lane thread, as the backend contract
asks) and runs one thread per lane: one per sensor, and "prior_map" on the camera's
backend, so that a slow orbital map never sits in front of captures. The daemon's
event loop sends a (request, noise key) pair down a pipe to an idle lane of some
worker and gets the reply message back; N workers give every lane N slots, so N
requests of one sensor are computed at once, in separate processes (no shared GIL).

    pool = WorkerPool(factory, workers=2, log=log)   # factory: picklable, () -> {sensor: backend}
    hellos = pool.start()                            # blocking; {sensor: HelloReply} from worker 0
    reply = await pool.call("camera", capture, key)  # a Message; raises RequestError or WorkerError
    pool.close()

Worker processes are started with "spawn" (no inherited threads, GL or BVH state),
write nothing on stdout (the daemon's ready line is its only stdout), and exit when
the daemon's process goes away.
"""
from __future__ import annotations

import asyncio
import concurrent.futures
import multiprocessing as mp
import os
import sys
import threading
import time
import traceback
from typing import Any, Callable

from protocol.errors import RequestError
from protocol.messages import HelloReply, Message

from .service import BackendOutputError, Service

__all__ = ["WorkerPool", "WorkerError", "lanes_of", "llvmpipe_threads"]


class WorkerError(Exception):
    """A worker failed on a request (a backend bug) or died; the daemon answers `internal`."""

    def __init__(self, message: str, trace: str = ""):
        super().__init__(message)
        self.trace = trace


def lanes_of(backends: dict[str, Any]) -> list[str]:
    """The lanes a set of backends needs: one per sensor, plus prior_map when the camera has it."""
    lanes = list(backends)
    cam = backends.get("camera")
    if cam is not None and callable(getattr(cam, "prior_map", None)):
        lanes.append("prior_map")
    return lanes


def llvmpipe_threads(workers: int, cores: int | None = None) -> int:
    """LP_NUM_THREADS for each of `workers` rendering processes on `cores` cores (default: those
    this process may run on): its share of the cores, or 0 (the rendering thread rasterises
    itself) when the share is one core or less, since a single helper thread only adds a
    hand-over per draw while the renderer waits for it. The pixels do not depend on it."""
    if cores is None:
        try:
            cores = len(os.sched_getaffinity(0))
        except (AttributeError, OSError):
            cores = os.cpu_count() or 1
    share = max(1, int(cores)) // max(1, int(workers))
    return share if share >= 2 else 0


# ---------------------------------------------------------------- worker process side
def _lane_loop(pipe, svc: Service) -> None:
    while True:
        try:
            job = pipe.recv()
        except (EOFError, OSError):
            return
        if job is None:
            return
        msg, key = job
        try:
            out = ("ok", svc.reply(msg, key, lambda: 0))
        except RequestError as exc:
            out = ("request_error", exc.code, exc.message, exc.request_id)
        except BackendOutputError as exc:
            out = ("internal", str(exc), "")
        except Exception as exc:  # a backend failure is reported, the worker keeps serving
            out = ("internal", f"{type(exc).__name__}: {exc}", traceback.format_exc(limit=6))
        try:
            pipe.send(out)
        except (OSError, EOFError):
            return
        del out, msg


def _worker_main(factory: Callable[[], dict[str, Any]], pipes: dict[str, Any], control, parent_pid: int,
                 workers: int) -> None:
    # stdout belongs to the daemon's ready line: anything a backend prints goes to stderr.
    os.dup2(2, 1)
    sys.stdout = sys.stderr
    # The software rasteriser (Mesa llvmpipe) starts a thread per core in every GL context; with
    # N workers each gets its share of the cores instead, unless the environment sets it.
    os.environ.setdefault("LP_NUM_THREADS", str(llvmpipe_threads(workers)))
    try:
        backends = factory()
        services = {s: Service(s, b) for s, b in backends.items()}
        hellos = {s: svc.build_hello() for s, svc in services.items()}
        lanes = lanes_of(backends)
    except BaseException as exc:
        control.send(("error", f"{type(exc).__name__}: {exc}", traceback.format_exc(limit=8)))
        return
    control.send(("ready", hellos, lanes))
    threads = []
    for lane, pipe in pipes.items():
        if lane not in lanes:
            continue
        svc = services["camera" if lane == "prior_map" else lane]
        t = threading.Thread(target=_lane_loop, args=(pipe, svc), name=f"ts-worker-{lane}", daemon=True)
        t.start()
        threads.append(t)
    # Exit when the daemon is gone (re-parented) or says so on the control pipe.
    while True:
        if os.getppid() != parent_pid:
            os._exit(0)
        try:
            if control.poll(1.0):
                control.recv()
                break
        except (EOFError, OSError):
            break
    for pipe in pipes.values():
        try:
            pipe.close()
        except OSError:
            pass
    for svc in services.values():
        close = getattr(svc.backend, "close", None)
        if callable(close):
            try:
                close()
            except Exception:
                pass
    os._exit(0)


# ---------------------------------------------------------------- daemon side
class _Slot:
    """One lane of one worker process: a pipe and a flag."""

    def __init__(self, worker: int, lane: str, pipe):
        self.worker, self.lane, self.pipe = worker, lane, pipe
        self.alive = True

    def roundtrip(self, job) -> tuple:
        self.pipe.send(job)
        return self.pipe.recv()


class WorkerPool:
    #: Every lane a worker may serve; a worker reports which of them its backends need.
    ALL_LANES = ("camera", "thermal", "lidar", "truth", "prior_map")

    def __init__(self, factory: Callable[[], dict[str, Any]], workers: int, log, start_timeout_s: float = 1800.0):
        if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
            raise ValueError(f"workers must be an int >= 1, got {workers!r}")
        self.factory, self.workers, self.log = factory, workers, log
        self.lanes: list[str] = []
        self.start_timeout_s = float(start_timeout_s)
        self._procs: list[Any] = []
        self._controls: list[Any] = []
        self._slots: list[_Slot] = []
        self._idle: dict[str, asyncio.Queue] = {}
        self._alive: dict[str, int] = {}
        self._threads: concurrent.futures.ThreadPoolExecutor | None = None

    def start(self) -> dict[str, HelloReply]:
        """Start the workers and wait until each has built its backends (blocking)."""
        ctx = mp.get_context("spawn")
        for w in range(self.workers):
            ours, theirs = {}, {}
            for lane in self.ALL_LANES:
                a, b = ctx.Pipe(duplex=True)
                ours[lane], theirs[lane] = a, b
            c_ours, c_theirs = ctx.Pipe(duplex=True)
            p = ctx.Process(target=_worker_main, args=(self.factory, theirs, c_theirs, os.getpid(), self.workers),
                            name=f"ts-worker-{w}", daemon=True)
            p.start()
            for b in theirs.values():
                b.close()
            c_theirs.close()
            self._procs.append(p)
            self._controls.append(c_ours)
            self._slots.extend(_Slot(w, lane, ours[lane]) for lane in self.ALL_LANES)
        hellos: dict[str, HelloReply] | None = None
        deadline = time.monotonic() + self.start_timeout_s
        for w, c in enumerate(self._controls):
            if not c.poll(max(0.0, deadline - time.monotonic())):
                self.close()
                raise ValueError(f"worker {w} did not build its backends within {self.start_timeout_s:g} s")
            try:
                status = c.recv()
            except (EOFError, OSError):
                self.close()
                raise ValueError(f"worker {w} exited while building its backends (exit code "
                                 f"{self._procs[w].exitcode})") from None
            if status[0] != "ready":
                self.close()
                raise ValueError(f"worker {w} could not build its backends: {status[1]}\n{status[2]}")
            if hellos is None:
                hellos, self.lanes = status[1], list(status[2])
        self._slots = [s for s in self._slots if s.lane in self.lanes]
        self._threads = concurrent.futures.ThreadPoolExecutor(max_workers=len(self._slots),
                                                              thread_name_prefix="ts-pool-io")
        return hellos or {}

    def attach(self) -> None:
        """Make the idle-slot queues; call on the event loop that will call call()."""
        for lane in self.lanes:
            self._idle[lane] = asyncio.Queue()
            self._alive[lane] = 0
        for s in self._slots:
            self._idle[s.lane].put_nowait(s)
            self._alive[s.lane] += 1

    async def call(self, lane: str, msg: Message, key: int) -> Message:
        if lane not in self._idle:
            raise WorkerError(f"no worker lane {lane!r}")
        if self._alive[lane] == 0:
            raise WorkerError(f"every worker process of lane {lane!r} has exited")
        while True:
            slot = await self._idle[lane].get()
            if slot is None:  # the last slot died while we waited
                self._idle[lane].put_nowait(None)
                raise WorkerError(f"every worker process of lane {lane!r} has exited")
            if slot.alive:
                break
        loop = asyncio.get_running_loop()
        try:
            out = await loop.run_in_executor(self._threads, slot.roundtrip, (msg, key))
        except (EOFError, OSError, BrokenPipeError) as exc:
            self._retire(slot.worker)
            self.log("worker_exit", lane, None, {"worker": slot.worker, "error": repr(exc),
                                                 "exitcode": self._procs[slot.worker].exitcode})
            raise WorkerError(f"worker {slot.worker} exited while computing {msg.op} ({exc!r})") from None
        except BaseException:
            # Cancelled (server shutdown) mid-call: the pipe's state is unknown, retire the slot.
            self._retire_slot(slot)
            raise
        self._idle[lane].put_nowait(slot)
        kind = out[0]
        if kind == "ok":
            return out[1]
        if kind == "request_error":
            raise RequestError(out[1], out[2], out[3])
        raise WorkerError(out[1], out[2])

    def _retire_slot(self, slot: _Slot) -> None:
        if slot.alive:
            slot.alive = False
            self._alive[slot.lane] -= 1
            if self._alive[slot.lane] == 0:
                self._idle[slot.lane].put_nowait(None)  # wakes whoever waits for this lane

    def _retire(self, worker: int) -> None:
        """A worker process is gone: none of its lanes takes requests any more."""
        for s in self._slots:
            if s.worker == worker:
                self._retire_slot(s)

    def close(self) -> None:
        for c in self._controls:
            try:
                c.send("stop")
            except (OSError, EOFError):
                pass
        for s in self._slots:
            try:
                s.pipe.close()
            except OSError:
                pass
        for p in self._procs:
            p.join(10.0)
            if p.is_alive():
                p.terminate()
                p.join(5.0)
        for c in self._controls:
            try:
                c.close()
            except OSError:
                pass
        if self._threads is not None:
            self._threads.shutdown(wait=False, cancel_futures=True)
