"""The one check the error-text tables of the protocol, controller and dual-stage tests share."""

from __future__ import annotations

from collections.abc import Callable

import pytest


def assert_raises_exactly(exc: type[Exception], text: str, fn: Callable[[], object]) -> None:
    """``fn()`` raises ``exc`` whose text is ``text``, character for character."""
    with pytest.raises(exc) as e:
        fn()
    assert str(e.value) == text, f"{str(e.value)!r} != {text!r}"


def assert_raises_with_prefix(exc: type[Exception], prefix: str, fn: Callable[[], object]) -> None:
    """``fn()`` raises ``exc`` whose text starts with ``prefix`` and says more after it."""
    with pytest.raises(exc) as e:
        fn()
    msg = str(e.value)
    assert msg.startswith(prefix) and len(msg) > len(prefix), msg
