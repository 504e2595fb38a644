"""``precision="auto"``: bf16 only where this CPU runs bf16 matmuls natively, else fp32."""

from __future__ import annotations

import pytest

from dexfuture.models import precision as P
from tests.train.predictor_fixtures import TinyEncoder


def test_auto_follows_the_measured_bf16_speed(monkeypatch):
    monkeypatch.setattr(P, "native_bf16", lambda: False)
    assert P.resolve_precision("auto") == "fp32"
    assert TinyEncoder(precision="auto").precision == "fp32"
    monkeypatch.setattr(P, "native_bf16", lambda: True)
    assert P.resolve_precision("auto") == "bf16"
    assert TinyEncoder(precision="auto").precision == "bf16"


def test_an_explicit_precision_is_taken_as_asked_and_an_unknown_one_is_refused():
    assert P.resolve_precision("fp32") == "fp32"
    assert P.resolve_precision("bf16") == "bf16"
    assert isinstance(P.native_bf16(), bool)
    with pytest.raises(ValueError, match="precision: expected one of auto, fp32, bf16, got 'fp16'"):
        P.resolve_precision("fp16")
