"""The noise families of `fgloc.world.noise`: each has the shape it says, on the channel."""

from __future__ import annotations

import numpy as np
import pytest

from fgloc.core.errors import ConfigError
from fgloc.world.noise import FAMILIES
from fgloc.world.radio import (
    PROFILES,
    RangeChannel,
    Wall,
    gps_errors,
    radio_names,
    radio_profile,
)

WALL = Wall(0.0, -1.0, 0.0, 1.0, bias_m=0.06, loss_db=3.0)


def _errors(name: str, n: int = 4000, walls: int = 1) -> tuple[np.ndarray, list]:
    channel = RangeChannel(radio_profile(name), np.random.default_rng(7))
    out, labels = [], []
    for k in range(n):
        measured, label = channel.measure(k / 6.0, "a", "b", 20.0, [WALL] * walls)
        out.append(measured - 20.0)
        labels.append(label)
    return np.array(out), labels


def test_every_family_parses_on_every_profile() -> None:
    for base in PROFILES:
        for family in FAMILIES:
            assert radio_profile(f"{base}+{family}@2").name == f"{base}+{family}@2"
    assert radio_names("families") == [f"typical+{f}" for f in FAMILIES]
    assert radio_names("harsh+families@0.5")[0] == "harsh+gaussian@0.5"


@pytest.mark.parametrize("name", ["typical+nope", "nope+gaussian", "typical+gaussian@0", "x@"])
def test_unknown_family_or_strength_is_a_config_error(name: str) -> None:
    with pytest.raises(ConfigError):
        radio_profile(name)


def test_gaussian_has_no_tail() -> None:
    err, _ = _errors("typical+gaussian")
    sigma = radio_profile("typical").sigma_at(20.0)
    assert abs(np.std(err) - sigma) < 0.05 * sigma and np.max(np.abs(err)) < 5 * sigma


def test_nlos_iid_is_a_mixture_drawn_per_range() -> None:
    _, labels = _errors("typical+nlos-iid")
    nlos = np.array([lab.nlos_m for lab in labels])
    hit = nlos > 0
    assert 0.35 < hit.mean() < 0.45 and nlos[hit].min() >= 0.2 and nlos[hit].max() <= 1.5
    # independent per range: the next range's state is not the last one's
    assert abs(np.mean(hit[1:] & hit[:-1]) - hit.mean() ** 2) < 0.03


def test_nlos_episodes_persist() -> None:
    _, labels = _errors("typical+nlos-episodes")
    hit = np.array([lab.nlos_m > 0 for lab in labels])
    assert np.mean(hit[1:] == hit[:-1]) > 0.98


def test_multipath_is_a_negative_tail() -> None:
    err, labels = _errors("typical+multipath")
    assert all(lab.nlos_m == 0 for lab in labels)
    assert np.mean(err < -0.3) > 0.02 and np.mean(err > 0.45) < 0.001 and err.min() > -0.9


def test_outliers_are_gross_and_rare() -> None:
    _, labels = _errors("typical+outliers")
    out = np.array([lab.outlier_m for lab in labels])
    assert 0.02 < np.mean(out > 0) < 0.04 and out[out > 0].min() >= 1.0


def test_sigma_wrong_declares_less_than_it_has() -> None:
    p = radio_profile("typical+sigma-wrong")
    assert p.declared_sigma_m == pytest.approx(p.sigma_m / 2)
    assert radio_profile("typical").declared_sigma_m == radio_profile("typical").sigma_m


def test_gps_walk_wanders_and_gm_stays_near_its_sigma() -> None:
    rng = np.random.default_rng(3)
    walk = np.array(
        [gps_errors(radio_profile("typical+gps-walk"), 3000, 0.2, rng)[-1, 0] for _ in range(40)]
    )
    gm = np.array(
        [gps_errors(radio_profile("typical+gps-gm"), 3000, 0.2, rng)[-1, 0] for _ in range(40)]
    )
    # after 600 s a 0.3 m/sqrt(s) walk has spread ~7 m beyond its 1.9 m start
    assert np.std(walk) > 4.0
    assert np.std(gm) < 4.0
