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
    from trfcd.estimation.types import OPTIONAL_INPUTS, VELOCITY_INPUTS, Input

    names = [n.strip().lower() for n in text.split(",") if n.strip()]
    known = [b.name.lower() for b in Input if b & OPTIONAL_INPUTS and b.name]
    bits = 0
    for n in names:
        if n not in known:
            raise argparse.ArgumentTypeError(f"{n!r} is not an input the estimator can do without ({', '.join(known)})")
        bits |= int(Input[n.upper()])
    if bits & VELOCITY_INPUTS == VELOCITY_INPUTS:
        raise argparse.ArgumentTypeError("not both gnss_velocity and wheel_speed: one of them must give the speed")
    return bits
