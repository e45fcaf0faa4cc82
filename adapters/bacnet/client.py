"""A synchronous BACnet/IP client on bacpypes3: its own asyncio loop in a daemon thread.

The control loop is synchronous; :class:`BACnetClient` owns one bacpypes3 ``Application`` bound to
one local UDP port (bacpypes3 binds with ``reuse_port``: never share a port between processes) and
bridges calls with ``asyncio.run_coroutine_threadsafe`` plus a wall-clock timeout.

Every request result is a :class:`Result`: ``ok`` with a Python value, or an error *kind*:

* ``timeout``  - no answer within the device's timeout (after its retries), or an abort
  ``no-response``;
* ``reject``   - the device rejected the request (e.g. an unrecognized service: no RPM);
* ``abort``    - the device aborted it (e.g. segmentation-not-supported, buffer overflow);
* ``error``    - a BACnet Error PDU or property-access error, with ``error_class:error_code``
  (``object:unknown-object``, ``property:unknown-property``, ``property:write-access-denied``...).

Errors come back as values, they are never raised out of the request helpers (bacpypes3 raises some
and returns others; both are caught here).
"""

from __future__ import annotations

import asyncio
import logging
import threading
from concurrent.futures import TimeoutError as FutureTimeout
from dataclasses import dataclass
from typing import Any, Awaitable, Callable, Sequence

log = logging.getLogger(__name__)

__all__ = ["BACnetClient", "Result", "ObjRef", "parse_object_id", "decode_value", "priority_slots"]

# The priority array slots are 1..16; our own bound of outstanding requests per device.
_MAX_IN_FLIGHT = 8


@dataclass(frozen=True, slots=True)
class ObjRef:
    """An object on a device: ``("analog-value", 3)``."""

    object_type: str
    instance: int

    def __str__(self) -> str:
        return f"{self.object_type},{self.instance}"


def parse_object_id(text: str | ObjRef) -> ObjRef:
    """``"analog-input,3"`` / ``"analog-input:3"`` / ``"analogInput,3"`` -> ObjRef (validated)."""
    if isinstance(text, ObjRef):
        return text
    s = str(text).strip()
    for sep in (",", ":"):
        if sep in s:
            t, _, inst = s.partition(sep)
            break
    else:
        raise ValueError(f"object {text!r}: expected 'object-type,instance' such as 'analog-input,3'")
    from bacpypes3.primitivedata import ObjectType

    t = t.strip()
    try:
        otype = ObjectType(t)
    except (ValueError, TypeError, KeyError):
        raise ValueError(f"object {text!r}: unknown object type {t!r}") from None
    try:
        n = int(inst.strip())
    except ValueError:
        raise ValueError(f"object {text!r}: instance {inst.strip()!r} is not an integer") from None
    if not 0 <= n < 4194303:
        raise ValueError(f"object {text!r}: instance {n} outside 0..4194302")
    return ObjRef(str(otype), n)


@dataclass(frozen=True, slots=True)
class Result:
    value: Any = None
    kind: str = "ok"  # ok | timeout | reject | abort | error
    detail: str = ""

    @property
    def ok(self) -> bool:
        return self.kind == "ok"

    def describe(self) -> str:
        return self.kind if not self.detail else f"{self.kind}: {self.detail}"


def _classify(err: Any) -> Result:
    """Map a bacpypes3 error/reject/abort (PDU, exception or ErrorType) to a Result."""
    from bacpypes3.apdu import AbortPDU, ErrorRejectAbortNack, RejectPDU

    if isinstance(err, RejectPDU):
        return Result(None, "reject", str(err.apduAbortRejectReason))
    if isinstance(err, AbortPDU):
        reason = str(err.apduAbortRejectReason)
        return Result(None, "timeout" if reason == "no-response" else "abort", reason)
    ec = getattr(err, "errorClass", None)
    code = getattr(err, "errorCode", None)
    if ec is not None or code is not None:
        return Result(None, "error", f"{ec}:{code}")
    if isinstance(err, ErrorRejectAbortNack):
        return Result(None, "error", str(err))
    name = type(err).__name__
    if "Reject" in name:
        return Result(None, "reject", str(err))
    if "Abort" in name:
        return Result(None, "abort", str(err))
    return Result(None, "error", f"{name}: {err}")


def decode_value(v: Any) -> Any:
    """bacpypes3 primitive -> Python (float, int, str, bool, None, list of priority slots)."""
    from bacpypes3.primitivedata import Atomic, BitString, CharacterString, Enumerated, Null

    if v is None or isinstance(v, Null):
        return None
    if hasattr(v, "_choice") and not isinstance(v, (list, tuple)):
        return _priority_value(v)  # a Choice (PriorityValue, OptionalUnsigned, ...)
    if isinstance(v, bool):
        return v
    if isinstance(v, (int, float)) and not isinstance(v, Enumerated):
        return float(v) if isinstance(v, float) else int(v)
    if isinstance(v, CharacterString):
        return str(v)
    if isinstance(v, Enumerated):
        return str(v)
    if isinstance(v, BitString):
        return list(v)
    if isinstance(v, Atomic):
        return v
    if isinstance(v, (list, tuple)):
        return [_priority_value(x) if hasattr(x, "_choice") else decode_value(x) for x in v]
    return v


def _priority_value(pv: Any) -> Any:
    choice = getattr(pv, "_choice", None)
    if choice is None or choice == "null":
        return None
    val = getattr(pv, choice)
    try:
        return float(val)
    except (TypeError, ValueError):
        return decode_value(val)


def priority_slots(value: Any) -> list[Any]:
    """A decoded priority array -> 16 entries (None = relinquished)."""
    if not isinstance(value, list):
        raise TypeError(f"not a priority array: {value!r}")
    out = list(value)[:16]
    return out + [None] * (16 - len(out))


def _is_error(v: Any) -> bool:
    from bacpypes3.apdu import ErrorRejectAbortNack

    if isinstance(v, ErrorRejectAbortNack):
        return True
    return type(v).__name__ == "ErrorType" or (hasattr(v, "errorClass") and hasattr(v, "errorCode"))


def _check_port_free(address: str, port: int) -> None:
    """bacpypes3 binds with SO_REUSEPORT: a second process on a busy port would silently share
    (and steal) its traffic. A plain bind, without reuse, tells whether anyone holds the port."""
    import errno
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind((address, port))
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                raise RuntimeError(
                    f"UDP port {address}:{port} is already in use by another process; give every BACnet "
                    "process its own port (adapter.options.local_port)") from None
            raise RuntimeError(f"cannot bind {address}:{port}: {exc.strerror}") from None


class BACnetClient:
    """One bacpypes3 Application on a background event loop; synchronous, thread-safe calls."""

    def __init__(
        self,
        address: str = "127.0.0.1",
        port: int = 47808,
        instance: int = 599,
        name: str = "regula",
        *,
        max_timeout_s: float = 5.0,
        start_timeout_s: float = 10.0,
    ) -> None:
        self.address, self.port, self.instance, self.name = address, port, instance, name
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._run, name=f"bacnet-{port}", daemon=True)
        self._ready = threading.Event()
        self._start_error: BaseException | None = None
        self._sems: dict[str, asyncio.Semaphore] = {}
        self._closed = False
        self._max_timeout_s = max_timeout_s
        self.app: Any = None
        _check_port_free(address, port)
        self._thread.start()
        if not self._ready.wait(start_timeout_s):
            raise RuntimeError(f"BACnet application on {address}:{port} did not start")
        if self._start_error is not None:
            raise RuntimeError(f"cannot bind BACnet/IP on {address}:{port}: {self._start_error}") from self._start_error

    # ------------------------------------------------------------------ loop
    def _run(self) -> None:
        asyncio.set_event_loop(self._loop)
        try:
            self._loop.run_until_complete(self._start())
        except BaseException as exc:  # noqa: BLE001 - reported to the constructor
            self._start_error = exc
            self._ready.set()
            return
        self._ready.set()
        self._loop.run_forever()
        try:
            self._loop.run_until_complete(self._loop.shutdown_asyncgens())
        finally:
            self._loop.close()

    async def _start(self) -> None:
        from bacpypes3.app import Application
        from bacpypes3.argparse import SimpleArgumentParser

        args = SimpleArgumentParser().parse_args(
            ["--name", self.name, "--instance", str(self.instance), "--address", f"{self.address}/32:{self.port}"]
        )
        self.app = Application.from_args(args)
        # Our own timeouts and retries per device (asyncio.wait_for); the stack's own transaction
        # timer only bounds how long a cancelled request keeps its invoke id.
        self.app.device_object.apduTimeout = int(self._max_timeout_s * 1000)
        self.app.device_object.numberOfApduRetries = 0

    def call(self, fn: Callable[[], Awaitable[Any]], timeout_s: float) -> Any:
        """Run ``fn()`` on the client loop and wait for it (``TimeoutError`` past ``timeout_s``)."""
        if self._closed:
            raise RuntimeError("the BACnet client is closed")
        fut = asyncio.run_coroutine_threadsafe(fn(), self._loop)
        try:
            return fut.result(timeout_s)
        except FutureTimeout:
            fut.cancel()
            raise TimeoutError(f"BACnet operation did not finish within {timeout_s:g} s") from None

    def spawn(self, coro: Awaitable[Any]) -> Any:
        """Schedule a coroutine on the client loop (returns a concurrent Future)."""
        return asyncio.run_coroutine_threadsafe(coro, self._loop)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True

        async def _stop() -> None:
            if self.app is not None:
                self.app.close()
            for t in asyncio.all_tasks():
                if t is not asyncio.current_task():
                    t.cancel()

        try:
            asyncio.run_coroutine_threadsafe(_stop(), self._loop).result(5)
        except Exception:  # noqa: BLE001 - best effort
            pass
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(timeout=5)

    # ------------------------------------------------------------------ requests (async, on the loop)
    def _sem(self, address: str) -> asyncio.Semaphore:
        s = self._sems.get(address)
        if s is None:
            s = self._sems[address] = asyncio.Semaphore(_MAX_IN_FLIGHT)
        return s

    async def _request(self, address: str, make: Callable[[], Awaitable[Any]], timeout_s: float, retries: int) -> Result:
        last = Result(None, "timeout", f"no answer from {address} within {timeout_s:g} s")
        for _attempt in range(retries + 1):
            async with self._sem(address):
                try:
                    value = await asyncio.wait_for(make(), timeout_s)
                except asyncio.TimeoutError:
                    last = Result(None, "timeout", f"no answer from {address} within {timeout_s:g} s x {retries + 1}")
                    continue
                except asyncio.CancelledError:
                    raise
                except BaseException as exc:  # bacpypes3 raises Error/Reject/Abort PDUs
                    r = _classify(exc)
                    if r.kind == "timeout":
                        last = r
                        continue
                    return r
            if _is_error(value):
                r = _classify(value)
                if r.kind == "timeout":
                    last = r
                    continue
                return r
            return Result(value)
        return last

    async def read(self, address: str, obj: ObjRef, prop: str = "present-value", *, timeout_s: float = 2.0,
                   retries: int = 1) -> Result:
        from bacpypes3.pdu import Address
        from bacpypes3.primitivedata import ObjectIdentifier

        addr, oid = Address(address), ObjectIdentifier(f"{obj.object_type},{obj.instance}")
        r = await self._request(address, lambda: self.app.read_property(addr, oid, prop), timeout_s, retries)
        return Result(decode_value(r.value)) if r.ok else r

    async def read_multiple(self, address: str, specs: Sequence[tuple[ObjRef, str]], *, timeout_s: float = 2.0,
                            retries: int = 1) -> Result:
        """One ReadPropertyMultiple; ``value`` = {(ObjRef, prop): Result} for every spec."""
        from bacpypes3.pdu import Address
        from bacpypes3.primitivedata import ObjectIdentifier

        addr = Address(address)
        by_obj: dict[ObjRef, list[str]] = {}
        for obj, prop in specs:
            by_obj.setdefault(obj, []).append(prop)
        params: list[Any] = []
        for obj, props in by_obj.items():
            params += [ObjectIdentifier(f"{obj.object_type},{obj.instance}"), list(props)]
        r = await self._request(address, lambda: self.app.read_property_multiple(addr, list(params)), timeout_s, retries)
        if not r.ok:
            return r
        if r.value is None:
            return Result(None, "error", "invalid ReadPropertyMultiple response")
        out: dict[tuple[ObjRef, str], Result] = {}
        for oid, pid, _idx, val in r.value:
            key = (ObjRef(str(oid[0]), int(oid[1])), str(pid))
            if _is_error(val):
                out[key] = _classify(val)
            elif val is None:
                out[key] = Result(None, "error", "property:unsupported-datatype")
            else:
                out[key] = Result(decode_value(val))
        for obj, prop in specs:
            out.setdefault((obj, prop), Result(None, "error", "property:missing-from-response"))
        return Result(out)

    async def write(self, address: str, obj: ObjRef, value: float | None, *, priority: int | None,
                    prop: str = "present-value", timeout_s: float = 2.0, retries: int = 1) -> Result:
        """Write a Real (or Null = relinquish, when ``value`` is None) at ``priority``."""
        from bacpypes3.pdu import Address
        from bacpypes3.primitivedata import Null, ObjectIdentifier, Real

        addr, oid = Address(address), ObjectIdentifier(f"{obj.object_type},{obj.instance}")
        v = Null(()) if value is None else Real(float(value))
        return await self._request(
            address, lambda: self.app.write_property(addr, oid, prop, v, priority=priority), timeout_s, retries)

    async def who_is(self, address: str, timeout_s: float = 3.0) -> list[Any]:
        from bacpypes3.pdu import Address

        return list(await asyncio.wait_for(self.app.who_is(address=Address(address), timeout=timeout_s),
                                           timeout_s + 1.0) or [])

    # ------------------------------------------------------------------ sync conveniences
    def read_sync(self, address: str, obj: str | ObjRef, prop: str = "present-value", timeout_s: float = 2.0) -> Result:
        o = parse_object_id(obj)
        return self.call(lambda: self.read(address, o, prop, timeout_s=timeout_s, retries=0), timeout_s + 2)

    def write_sync(self, address: str, obj: str | ObjRef, value: float | None, priority: int | None,
                   timeout_s: float = 2.0) -> Result:
        o = parse_object_id(obj)
        return self.call(lambda: self.write(address, o, value, priority=priority, timeout_s=timeout_s, retries=0),
                         timeout_s + 2)
