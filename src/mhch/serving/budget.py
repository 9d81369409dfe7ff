"""A hard wall-clock budget for the CPU work of preparing request text.

Tokenising and tagging raw text (jieba, jieba.posseg, SnowNLP) is pure Python, and its cost
depends on the text, not only its length: 2000 ordinary Chinese characters take about 0.1 s,
2000 random CJK characters about 7 s (jieba.posseg's HMM tagger runs over every character it
has no dictionary word for). A size limit alone cannot bound that, and pure-Python work in a
thread cannot be cancelled from outside, so :func:`run_within` arms a timer that raises
:class:`BudgetExceeded` inside the working thread (``PyThreadState_SetAsyncExc``, the
interpreter's own mechanism for this) when the budget runs out. The exception derives from
BaseException so that no ``except Exception`` in a library swallows it, and a pending one is
cleared when the work finishes in time, so it can never surface later in unrelated code.

A process pool would give the same bound with a kill, but it would add a round trip to
every request and a cold worker (seconds of dictionary loading) after every kill.
"""

from __future__ import annotations

import ctypes
import threading
import time
from collections.abc import Callable
from typing import TypeVar

T = TypeVar("T")

_set_async_exc = ctypes.pythonapi.PyThreadState_SetAsyncExc
_set_async_exc.argtypes = (ctypes.c_ulong, ctypes.py_object)
_set_async_exc.restype = ctypes.c_int


class BudgetExceeded(BaseException):  # noqa: N818 (not an error class; it is raised into a thread)
    """Raised inside the working thread when its budget runs out."""


def run_within(seconds: float, work: Callable[[], T]) -> tuple[T, float]:
    """``work()`` in this thread, stopped with :class:`BudgetExceeded` after ``seconds``.
    Returns its result and the seconds it took."""
    thread_id = threading.get_ident()
    lock = threading.Lock()
    state = {"done": False, "fired": False}

    def fire() -> None:
        with lock:
            if not state["done"]:
                state["fired"] = True
                _set_async_exc(thread_id, ctypes.py_object(BudgetExceeded))

    timer = threading.Timer(seconds, fire)
    timer.daemon = True
    start = time.perf_counter()
    try:
        timer.start()
        try:
            result = work()
        finally:
            with lock:
                state["done"] = True
                if state["fired"]:  # raised but maybe not yet delivered: clear it, then re-raise below
                    _set_async_exc(thread_id, ctypes.py_object())
            timer.cancel()
    except BudgetExceeded:
        raise BudgetExceeded(f"more than {seconds:g} s") from None
    if state["fired"]:
        raise BudgetExceeded(f"more than {seconds:g} s")
    return result, time.perf_counter() - start
