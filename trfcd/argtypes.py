"""argparse types shared by the commands: a bad value is a one-line usage error, never a traceback."""

from __future__ import annotations

import argparse


def positive_int(text: str) -> int:
    """An argparse type: an integer >= 1."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {text}")
    return v


def optional_inputs(text: str) -> int:
    """An argparse type: comma-separated inputs a car may lack (suspension, gnss_velocity, wheel_speed, torque), as
    Input bits; never a required one, nor both sources of the car's speed."""
    from trfcd.estimation.types import optional_input_bits

    try:
        return optional_input_bits([n for n in text.split(",") if n.strip()])
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
