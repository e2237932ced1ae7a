"""The shared argument checks (sysid._validation): each rule accepts what it should and refuses the rest
with a ValueError that names the argument, what it must be and the value given."""

from __future__ import annotations

import re

import numpy as np
import pytest

import sysid
from sysid._validation import boolean, choice, integer, number, signal, signal_2d, siso_record, varying
from sysid.correlation import lagged_products
from sysid.signals import multisine, prbs

# --------------------------------------------------------------------------------------------------
# integer


@pytest.mark.parametrize("value", [3, np.int64(3), np.uint8(3), np.int32(3)])
def test_integer_accepts_python_and_numpy_ints(value):
    out = integer("n", value)
    assert out == 3 and type(out) is int


@pytest.mark.parametrize(
    ("value", "shown"),
    [
        (3.0, "3.0"),
        (np.float64(3.0), "3.0"),
        (2.5, "2.5"),
        (True, "True"),
        (np.True_, "True"),
        ("3", "'3'"),
        (None, "None"),
        (3 + 0j, r"\(3\+0j\)"),
    ],
)
def test_integer_refuses_floats_bools_and_the_rest(value, shown):
    with pytest.raises(ValueError, match=f"^n must be an integer; got {shown}$"):
        integer("n", value)


def test_integer_bounds_are_inclusive_and_named():
    assert integer("p", 1, minimum=1, maximum=12) == 1
    assert integer("p", 12, minimum=1, maximum=12) == 12
    with pytest.raises(ValueError, match=r"^p must be an integer in \[1, 12\]; got 0$"):
        integer("p", 0, minimum=1, maximum=12)
    with pytest.raises(ValueError, match=r"^p must be an integer in \[1, 12\]; got 13$"):
        integer("p", np.int64(13), minimum=1, maximum=12)  # shown as a plain int, not np.int64(13)
    with pytest.raises(ValueError, match="^delay must be an integer >= 0; got -1$"):
        integer("delay", -1, minimum=0)
    with pytest.raises(ValueError, match="^order must be an integer <= 100; got 101$"):
        integer("order", 101, maximum=100)
    with pytest.raises(ValueError, match=r"^p must be an integer in \[1, 12\]; got 2.0$"):
        integer("p", 2.0, minimum=1, maximum=12)  # the range is said even when the type is wrong


# --------------------------------------------------------------------------------------------------
# number


@pytest.mark.parametrize("value", [2, 2.0, np.float32(2.0), np.float64(2.0), np.int64(2)])
def test_number_accepts_real_numbers(value):
    out = number("x", value)
    assert out == 2.0 and type(out) is float


@pytest.mark.parametrize(
    ("value", "shown"),
    [
        (float("nan"), "nan"),
        (float("inf"), "inf"),
        (-np.inf, "-inf"),
        (True, "True"),
        (np.False_, "False"),
        ("0.5", "'0.5'"),
        (1j, "1j"),
        (None, "None"),
        ([0.5], r"\[0.5\]"),
    ],
)
def test_number_refuses_non_finite_bools_strings_and_complex(value, shown):
    with pytest.raises(ValueError, match=f"^x must be a finite number; got {shown}$"):
        number("x", value)


def test_number_refuses_an_integer_beyond_float_range():
    with pytest.raises(ValueError, match="^x must be a finite number; got "):
        number("x", 10**400)


def test_number_bounds_closed_and_open():
    assert number("zero_tol", 0.0, minimum=0, maximum=1, open_high=True) == 0.0
    with pytest.raises(ValueError, match=r"^zero_tol must be a number in \[0, 1\); got 1.0$"):
        number("zero_tol", 1.0, minimum=0, maximum=1, open_high=True)
    assert number("f", 1.0, minimum=0, maximum=1, open_low=True) == 1.0
    with pytest.raises(ValueError, match=r"^f must be a number in \(0, 1\]; got 0$"):
        number("f", 0, minimum=0, maximum=1, open_low=True)
    with pytest.raises(ValueError, match="^dt must be a finite number > 0; got 0.0$"):
        number("dt", 0.0, minimum=0, open_low=True)
    with pytest.raises(ValueError, match="^dt must be a finite number > 0; got inf$"):
        number("dt", np.inf, minimum=0, open_low=True)  # inf is > 0 but not finite
    assert number("dt", 1e-300, minimum=0, open_low=True) == 1e-300
    with pytest.raises(ValueError, match="^a must be a finite number >= 2; got 1.5$"):
        number("a", 1.5, minimum=2)
    with pytest.raises(ValueError, match="^a must be a finite number < 0.5; got 0.5$"):
        number("a", 0.5, maximum=0.5, open_high=True)
    with pytest.raises(ValueError, match=r"^bw must be a number in \(0, 25\); got 25.0$"):
        number("bw", 25.0, minimum=0, maximum=0.5 / 0.02, open_low=True, open_high=True)


# --------------------------------------------------------------------------------------------------
# boolean, choice


def test_boolean_takes_bools_only():
    assert boolean("refit", True) is True
    assert boolean("refit", np.False_) is False
    for bad, shown in ((1, "1"), (0, "0"), ("true", "'true'"), (None, "None")):
        with pytest.raises(ValueError, match=f"^refit must be True or False; got {shown}$"):
            boolean("refit", bad)


def test_choice_takes_one_of_the_names():
    assert choice("method", "exact", ("levinson", "exact")) == "exact"
    for bad, shown in (("burg", "'burg'"), ("Exact", "'Exact'"), (1, "1"), (None, "None")):
        with pytest.raises(ValueError, match=f"^method must be one of 'levinson', 'exact'; got {shown}$"):
            choice("method", bad, ("levinson", "exact"))


# --------------------------------------------------------------------------------------------------
# signals


def test_signal_returns_contiguous_float_samples():
    np.testing.assert_array_equal(signal("u", [1, 2, 3]), [1.0, 2.0, 3.0])
    x = np.arange(10.0)
    assert np.shares_memory(signal("u", x), x)  # no copy when not needed
    s = signal("u", x[::2])
    assert s.flags.c_contiguous and s.dtype == np.float64
    np.testing.assert_array_equal(s, x[::2])
    np.testing.assert_array_equal(signal("u", x[:, None]), x)  # one column is one channel


@pytest.mark.parametrize(
    ("x", "match"),
    [
        (
            np.ones((10, 2)),
            r"^u must be a non-empty array of shape \(samples,\) or \(samples, 1\); "
            r"got shape \(10, 2\)$",
        ),
        (np.ones((1, 10)), r"got shape \(1, 10\)$"),
        (np.ones((4, 1, 1)), r"got shape \(4, 1, 1\)$"),
        (np.ones(0), r"got shape \(0,\)$"),
        (3.0, r"got shape \(\)$"),
        (["a", "b"], r"^u must be an array of numbers of shape .*; got \['a', 'b'\]$"),
        ([[1.0], [2.0, 3.0]], "^u must be an array of numbers"),
    ],
)
def test_signal_refuses_other_shapes_and_non_numbers(x, match):
    with pytest.raises(ValueError, match=match):
        signal("u", x)


def test_signal_names_the_first_non_finite_sample_and_the_length():
    x = np.arange(20.0)
    x[[7, 12]] = [np.inf, np.nan]
    msg = r"^u must be finite; got inf at sample 7 \(2 of 20 values non-finite\)$"
    with pytest.raises(ValueError, match=msg):
        signal("u", x)
    big = np.full(4, 1e308)  # the sum overflows, the samples are finite
    np.testing.assert_array_equal(signal("u", big), big)
    with pytest.raises(ValueError, match="^r must have 5 samples; got 4$"):
        signal("r", np.ones(4), n_samples=5)


def test_signal_2d_channels():
    a = signal_2d("y", np.arange(6.0))
    assert a.shape == (6, 1)
    b = signal_2d("y", np.ones((6, 3)), n_samples=6)
    assert b.shape == (6, 3)
    x = np.ones((6, 3))
    x[4, 2] = np.nan
    with pytest.raises(ValueError, match=r"^y must be finite; got nan at sample 4, channel 2 \(1 of 18"):
        signal_2d("y", x)
    with pytest.raises(
        ValueError,
        match=r"^y must be a non-empty array of shape \(samples,\) or \(samples, "
        r"channels\); got shape \(6, 0\)$",
    ):
        signal_2d("y", np.ones((6, 0)))
    with pytest.raises(ValueError, match="^y must have 5 samples; got 6$"):
        signal_2d("y", np.ones((6, 3)), n_samples=5)


def test_siso_record_lengths():
    u, y = siso_record([1.0, 2.0], np.array([[3.0], [4.0]]))
    assert u.shape == y.shape == (2,)
    with pytest.raises(ValueError, match=r"^y must have as many samples as u \(2\); got 3$"):
        siso_record([1.0, 2.0], [1.0, 2.0, 3.0])


def test_varying_refuses_constant_channels_relative_to_their_level():
    msg = "^y must vary, a constant carries no information; got every sample at 2$"
    with pytest.raises(ValueError, match=msg):
        varying("y", np.full(50, 2.0))
    with pytest.raises(ValueError, match="^u must vary.*at 0$"):
        varying("u", np.zeros(50))
    level = 1e6 + 1e-7 * np.sin(np.arange(50.0))  # spread 2e-7 on a level of 1e6: constant to 1e-12
    with pytest.raises(ValueError, match="u must vary"):
        varying("u", level)
    tiny = 1e-9 * np.sin(np.arange(50.0))  # small but a real signal
    assert varying("u", tiny) is tiny
    two = np.c_[np.sin(np.arange(50.0)), np.ones(50)]
    with pytest.raises(ValueError, match=r"^r \(channel 1\) must vary"):
        varying("r", two)


# --------------------------------------------------------------------------------------------------
# the public functions apply the same rules


_U = np.random.default_rng(0).standard_normal(300)
_Y = np.convolve(_U, [0.0, 1.0, 0.5])[:300]

_CALLS = {
    "fmls": lambda v: sysid.fmls(_U, _Y, order=v, noise_order=1),
    "ls_arx": lambda v: sysid.ls_arx(_U, _Y, order=v),
    "order_sweep": lambda v: sysid.order_sweep(_U, _Y, max_order=v),
    "lp_check": lambda v: sysid.lp_check(_U, _Y, dt=0.02, p=v, q=0),
    "prbs": lambda v: prbs(v),
    "multisine": lambda v: multisine(v),
    "lagged_products": lambda v: lagged_products(_U[None, :], v),
    "ArxModel": lambda v: sysid.ArxModel(order=1, a=[1.0, -0.5], b=[1.0], delay=v),
}


@pytest.mark.parametrize("value", [4.0, True, "4"])
@pytest.mark.parametrize("call", sorted(_CALLS))
def test_integer_arguments_refuse_floats_and_bools_everywhere(call, value):
    with pytest.raises(ValueError, match=r"must be an integer.*; got " + re.escape(repr(value))):
        _CALLS[call](value)


@pytest.mark.parametrize(
    "call",
    [
        lambda: sysid.order_sweep(_U, _Y, dt=True),
        lambda: sysid.lp_check(_U, _Y, dt="0.02", p=2, q=0),
        lambda: multisine(100, dt=-1.0),
        lambda: prbs(7, amplitude=np.nan),
        lambda: sysid.ArxModel(order=1, a=[1.0, -0.5], b=[1.0], delay=1, dt=0.0),
    ],
)
def test_number_arguments_refuse_bools_strings_and_non_finite_everywhere(call):
    with pytest.raises(ValueError, match=r"(dt|amplitude) must be a finite number > 0; got "):
        call()


def test_signal_arguments_name_the_bad_sample_everywhere():
    y = _Y.copy()
    y[42] = np.nan
    for call in (
        lambda: sysid.fmls(_U, y, order=2, noise_order=1),
        lambda: sysid.msls(_U, y, order=2, noise_order=1),
        lambda: sysid.order_sweep(_U, y),
        lambda: sysid.lp_check(_U, y, dt=0.02, p=2, q=0),
    ):
        with pytest.raises(ValueError, match=r"^y must be finite; got nan at sample 42 \(1 of 300"):
            call()
