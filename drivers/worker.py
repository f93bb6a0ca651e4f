"""One worker thread per instrument (decision 0001).

Drivers are synchronous; the daemon's event loop never calls them directly. It awaits
``worker.call(fn, *args)``, which runs ``fn`` on the instrument's own thread, so a slow or hung
instrument delays only its own queue, never the REST API, and two callers can never interleave
bytes on one port.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import threading
from collections.abc import Callable
from typing import Any, TypeVar

T = TypeVar("T")


class InstrumentWorker:
    """A single-thread executor dedicated to one instrument."""

    def __init__(self, name: str):
        self.name = name
        self._executor = concurrent.futures.ThreadPoolExecutor(
            max_workers=1, thread_name_prefix=f"instrument-{name}"
        )
        self._thread_id: int | None = None
        self.native_id: int | None = None  # the kernel's id of its thread (scheduling)
        self._executor.submit(self._remember_thread).result()

    def _remember_thread(self) -> None:
        self._thread_id = threading.get_ident()
        self.native_id = threading.get_native_id()

    @property
    def on_worker_thread(self) -> bool:
        return threading.get_ident() == self._thread_id

    def submit(
        self, fn: Callable[..., T], /, *args: Any, **kwargs: Any
    ) -> concurrent.futures.Future[T]:
        """Queue ``fn`` on the instrument thread (from any thread)."""
        return self._executor.submit(fn, *args, **kwargs)

    def run(self, fn: Callable[..., T], /, *args: Any, **kwargs: Any) -> T:
        """Run ``fn`` on the instrument thread and wait (re-entrant from that thread)."""
        if self.on_worker_thread:
            return fn(*args, **kwargs)
        return self.submit(fn, *args, **kwargs).result()

    async def call(self, fn: Callable[..., T], /, *args: Any, **kwargs: Any) -> T:
        """Await ``fn`` run on the instrument thread without blocking the event loop."""
        return await asyncio.wrap_future(self.submit(fn, *args, **kwargs))

    def shutdown(self, wait: bool = True) -> None:
        self._executor.shutdown(wait=wait, cancel_futures=not wait)

    def __enter__(self) -> InstrumentWorker:
        return self

    def __exit__(self, *exc: object) -> None:
        self.shutdown()
