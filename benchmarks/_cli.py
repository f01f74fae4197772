"""Helpers shared by the benchmark scripts (not a benchmark itself)."""

from __future__ import annotations

import json


def parse_set(text, flag="--set"):
    """``KEY=VALUE`` -> (key, value), the value as JSON where it parses (numbers, true /
    false) and as the string otherwise."""
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise SystemExit(f"{flag} {text!r}: expected KEY=VALUE")
    try:
        return key, json.loads(value)
    except ValueError:
        return key, value
