"""TDNN numpy inference: equality with a straightforward reference, sign canonicalisation, file format checks."""

import json
import zipfile

import numpy as np
import pytest

from trfcd.errors import ConfigError
from trfcd.estimation.tdnn import TdnnModel, canonical_sign, card_path

T, H = 50, 50


def _random_model(rng, sign_canonical=False, taps=T, hidden=H):
    return TdnnModel(
        rng.normal(0, 0.3, (hidden, 2 * taps)),
        rng.normal(0, 0.3, hidden),
        rng.normal(0, 0.3, (1, hidden)),
        rng.normal(0, 0.3, 1),
        np.r_[np.full(taps, 0.1), np.full(taps, 0.02)] + rng.normal(0, 0.01, 2 * taps),
        np.r_[np.full(taps, 0.4), np.full(taps, 0.05)] * rng.uniform(0.8, 1.2, 2 * taps),
        0.75,
        0.25,
        taps=taps,
        sign_canonical=sign_canonical,
        domain_fyfz=(-0.9, 0.9),
        domain_alpha=(-0.12, 0.12),
    )


def _reference(m, wfz, wa):
    """The network written out plainly, one wheel at a time."""
    out = []
    for k in range(wfz.shape[0]):
        x = np.concatenate([wfz[k], wa[k]])
        if m.sign_canonical:
            x = x * (1.0 if wa[k].mean() >= 0 else -1.0)
        z = (x - m.x_mean) / m.x_std
        h = np.tanh(m.W1 @ z + m.b1)
        out.append(float((m.W2 @ h + m.b2)[0]) * m.y_std + m.y_mean)
    return np.array(out)


@pytest.mark.parametrize("sign_canonical", [False, True])
def test_predict_equals_reference(sign_canonical):
    rng = np.random.default_rng(0)
    m = _random_model(rng, sign_canonical)
    for _ in range(20):
        wfz = rng.normal(0, 0.5, (4, T))
        wa = rng.normal(0, 0.05, (4, T))
        np.testing.assert_allclose(m.predict(wfz, wa), _reference(m, wfz, wa), rtol=0, atol=1e-12)
    # non-contiguous views (the ring buffer hands out slices) give the same answer
    big = rng.normal(0, 0.5, (2, 4, 2 * T))
    np.testing.assert_allclose(
        m.predict(big[0, :, 7:57], big[1, :, 7:57]),
        _reference(m, big[0, :, 7:57].copy(), big[1, :, 7:57].copy()),
        atol=1e-12,
    )
    batch = m.predict_batch(rng.normal(0, 0.5, (37, T)), rng.normal(0, 0.05, (37, T)), chunk=8)
    assert batch.shape == (37,)


def test_predict_returns_fresh_arrays():
    rng = np.random.default_rng(1)
    m = _random_model(rng)
    wfz, wa = rng.normal(0, 0.5, (4, T)), rng.normal(0, 0.05, (4, T))
    a = m.predict(wfz, wa)
    b = m.predict(-wfz, wa)
    assert not np.shares_memory(a, b) and not np.array_equal(a, b)


def test_sign_canonical_maps_mirror_images_together():
    rng = np.random.default_rng(2)
    m = _random_model(rng, sign_canonical=True)
    wfz = rng.normal(-0.5, 0.1, (4, T))
    wa = np.abs(rng.normal(0.05, 0.01, (4, T)))
    np.testing.assert_allclose(m.predict(wfz, wa), m.predict(-wfz, -wa), atol=1e-12)
    assert canonical_sign(np.zeros((2, T))).tolist() == [1.0, 1.0]
    cf, ca = m.canonical(-wfz, -wa)
    np.testing.assert_allclose(ca, wa)
    np.testing.assert_allclose(cf, wfz)


def test_save_load_roundtrip(tmp_path):
    rng = np.random.default_rng(3)
    m = _random_model(rng, sign_canonical=True)
    m.domain_fz = np.array([2000.0, 4400.0])
    path = m.save(tmp_path / "tdnn.npz", card={"seed": 7, "mse": {"test": np.float64(1e-3)}})
    assert json.loads(card_path(path).read_text())["seed"] == 7
    m2 = TdnnModel.load(path)
    assert m2.card["mse"]["test"] == pytest.approx(1e-3)
    assert m2.sign_canonical and m2.taps == T and m2.model_id != 0
    np.testing.assert_array_equal(m2.domain_fz, [2000.0, 4400.0])
    np.testing.assert_array_equal(m2.domain_alpha, [-0.12, 0.12])
    wfz, wa = rng.normal(0, 0.5, (4, T)), rng.normal(0, 0.05, (4, T))
    np.testing.assert_array_equal(m2.predict(wfz, wa), m.predict(wfz, wa))
    with np.load(path, allow_pickle=False) as z:  # the documented keys, all plain arrays
        assert {"format_version", "taps", "W1", "b1", "W2", "b2", "x_mean", "x_std", "y_mean", "y_std"} <= set(z.files)
        assert int(z["format_version"]) == 1


def _write(path, **arrays):
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)
    return path


def _good_arrays(rng, taps=4, hidden=3):
    return {
        "format_version": np.int64(1),
        "taps": np.int64(taps),
        "W1": rng.normal(size=(hidden, 2 * taps)),
        "b1": np.zeros(hidden),
        "W2": np.ones((1, hidden)),
        "b2": np.zeros(1),
        "x_mean": np.zeros(2 * taps),
        "x_std": np.ones(2 * taps),
        "y_mean": np.float64(0.7),
        "y_std": np.float64(0.2),
    }


def _one_line_naming(exc, path):
    msg = str(exc.value)
    assert str(path) in msg and "\n" not in msg
    return msg


def test_bad_files_raise_config_error(tmp_path):
    rng = np.random.default_rng(4)
    missing = tmp_path / "nope.npz"
    with pytest.raises(ConfigError) as e:
        TdnnModel.load(missing)
    assert "not found" in _one_line_naming(e, missing)

    garbage = tmp_path / "garbage.npz"
    garbage.write_bytes(b"\x00\x01 not a zip at all")
    with pytest.raises(ConfigError) as e:
        TdnnModel.load(garbage)
    assert "not an .npz (zip) archive" in _one_line_naming(e, garbage)  # not numpy's guess at a pickle

    truncated = tmp_path / "trunc.npz"
    good = _write(tmp_path / "good.npz", **_good_arrays(rng))
    assert TdnnModel.load(good).taps == 4
    truncated.write_bytes(good.read_bytes()[:200])
    with pytest.raises(ConfigError) as e:
        TdnnModel.load(truncated)
    _one_line_naming(e, truncated)

    pickled = tmp_path / "pickled.npz"
    bad = _good_arrays(rng)
    bad["W1"] = np.array([{"evil": 1}], dtype=object)
    _write(pickled, **bad)
    with pytest.raises(ConfigError) as e:
        TdnnModel.load(pickled)
    _one_line_naming(e, pickled)

    cases = {
        "lacks": {k: v for k, v in _good_arrays(rng).items() if k != "b1"},
        "shape": {**_good_arrays(rng), "W1": rng.normal(size=(3, 7))},
        "non-finite": {**_good_arrays(rng), "b1": np.array([0.0, np.nan, 0.0])},
        "x_std": {**_good_arrays(rng), "x_std": np.zeros(8)},
        "format_version": {**_good_arrays(rng), "format_version": np.int64(99)},
        "domain_alpha": {**_good_arrays(rng), "domain_alpha": np.array([0.1, -0.1])},
        "unknown TDNN input block": {**_good_arrays(rng), "inputs": np.array(["fy_fz", "alpha", "speed"])},
        "inputs must be": {**_good_arrays(rng), "inputs": np.array([1, 2])},
        "x_mean has shape": {**_good_arrays(rng), "inputs": np.array(["fy_fz", "alpha", "fz"])},  # 8 + 1 columns
        "sign_canonical must be a boolean scalar": {**_good_arrays(rng), "sign_canonical": np.array([1, 0])},
    }
    for word, arrays in cases.items():
        p = _write(tmp_path / f"{word}.npz", **arrays)
        with pytest.raises(ConfigError) as e:
            TdnnModel.load(p)
        assert word in _one_line_naming(e, p).replace(str(p), "")  # in the cause, not just the file name

    badcard = _write(tmp_path / "card.npz", **_good_arrays(rng))
    card_path(badcard).write_text("{not json")
    with pytest.raises(ConfigError) as e:
        TdnnModel.load(badcard)
    _one_line_naming(e, card_path(badcard))
    assert zipfile.is_zipfile(badcard)
    # a card of the right JSON but the wrong shapes: one line naming the key, not an AttributeError later
    for text, word in (
        ('{"data": "x"}', "data must be a JSON object"),
        ('{"input_ranges": "x"}', "input_ranges must be a JSON object"),
        ('{"input_ranges": {"mass_scale": "ab"}}', "input_ranges.mass_scale must be [low, high]"),
        ('{"arbiter": 3}', "arbiter must be a JSON object"),
    ):
        card_path(badcard).write_text(text)
        with pytest.raises(ConfigError) as e:
            TdnnModel.load(badcard)
        assert word in _one_line_naming(e, card_path(badcard))


@pytest.mark.parametrize(
    "inputs",
    [
        ("fy_fz", "alpha", "fz"),
        ("fy_fz", "alpha", "alpha_partner"),
        ("fy_fz", "alpha", "fz_partner"),
        ("fy_fz", "alpha", "fz", "fy_fz_partner", "alpha_partner", "fz_partner"),
    ],
)
def test_every_input_block_layout_equals_the_row_form(inputs):
    """The 4-wheel path (weights per channel, partner in pair form) equals the plain row-by-row forward pass."""
    from trfcd.estimation.tdnn import build_inputs, input_layout

    rng = np.random.default_rng(len(inputs))
    T, H = 6, 5
    n_in = input_layout(inputs, T)[-1][1].stop
    m = TdnnModel(
        rng.normal(0, 0.3, (H, n_in)), rng.normal(0, 0.3, H), rng.normal(0, 0.3, (1, H)), np.zeros(1),
        rng.normal(0, 0.1, n_in), rng.uniform(0.5, 2.0, n_in), 0.7, 0.2, taps=T, inputs=inputs, sign_canonical=True,
    )  # fmt: skip
    for _ in range(5):
        wf, wa = rng.normal(0, 0.5, (4, T)), rng.normal(0, 0.05, (4, T))
        fz = rng.uniform(1500, 4500, 4)
        x = build_inputs({"fy_fz": wf, "alpha": wa}, {"fz": fz}, inputs)
        np.testing.assert_allclose(m.predict(wf, wa, None, fz), m.predict_x(x), rtol=0, atol=1e-12)
        # the estimator passes strided views of its ring buffer (channel, wheel, 2T), not contiguous windows
        ring = np.zeros((2, 4, 2 * T))
        ring[0, :, 3 : 3 + T], ring[1, :, 3 : 3 + T] = wf, wa
        np.testing.assert_allclose(
            m.predict(ring[0, :, 3 : 3 + T], ring[1, :, 3 : 3 + T], None, fz), m.predict_x(x), rtol=0, atol=1e-12
        )
        # the mirror image (odd blocks negated, wheels swapped) gives the swapped mu
        sw = [1, 0, 3, 2]
        np.testing.assert_allclose(
            m.predict(-wf[sw], -wa[sw], None, fz[sw]), m.predict(wf, wa, None, fz)[sw], atol=1e-12
        )
    if m.uses_partner:
        with pytest.raises(ValueError, match="whole cars"):
            m.predict(wf[:3], wa[:3], None, fz[:3])
