"""The environment encoding: parsing, validation and the gene vector."""

from __future__ import annotations

import math

import numpy as np
import pytest

from protocol.encoding import FLAT, GENE_VECTOR_MAXIMA, EncodingError, EnvEncoding

FULL = {
    "roughness": 1.5,
    "stump_height": [0.2, 0.6],
    "gap_width": [1.0, 2.0],
    "step_height": [0.4, 0.8],
    "step_number": 3,
}


def test_dict_round_trip() -> None:
    encoding = EnvEncoding.from_dict(FULL)
    assert encoding.to_dict() == FULL
    assert EnvEncoding.from_dict(encoding.to_dict()) == encoding


def test_missing_keys_mean_absent_and_flat() -> None:
    assert EnvEncoding.from_dict({}) == FLAT
    assert EnvEncoding.from_dict({"roughness": None}).roughness == 0.0
    partial = EnvEncoding.from_dict({"gap_width": [0, 0.8]})
    assert partial.obstacle_types == ("gap_width",)
    assert partial.stump_height is None and partial.step_number is None
    assert FLAT.obstacle_types == ()


@pytest.mark.parametrize(
    ("data", "field"),
    [
        ({"speed": 1}, "speed"),
        ({"stump_height": [0.6, 0.2]}, "stump_height"),
        ({"gap_width": [-1.0, 0.5]}, "gap_width[0]"),
        ({"roughness": -0.1}, "roughness"),
        ({"roughness": 10.5}, "roughness"),
        ({"stump_height": [0.0, 5.2]}, "stump_height[1]"),
        ({"gap_width": [0.0, 10.01]}, "gap_width[1]"),
        ({"step_height": [0.0, 0.4], "step_number": 10}, "step_number"),
        ({"step_height": [0.0, 0.4], "step_number": 0}, "step_number"),
        ({"step_height": [0.0, 0.4], "step_number": 1.5}, "step_number"),
        ({"roughness": math.nan}, "roughness"),
        ({"stump_height": [0.0, math.inf]}, "stump_height[1]"),
        ({"stump_height": [0.0, "1"]}, "stump_height[1]"),
        ({"stump_height": 0.5}, "stump_height"),
        ({"stump_height": [0.1, 0.2, 0.3]}, "stump_height"),
        ({"step_number": 2}, "step_number"),
        ({"roughness": True}, "roughness"),
        ({"stump_height": {"a": 1, "b": 2}}, "stump_height"),
        ({"stump_height": "01"}, "stump_height"),
    ],
)
def test_bad_encodings_name_the_field(data: dict, field: str) -> None:
    with pytest.raises(EncodingError) as error:
        EnvEncoding.from_dict(data)
    assert field in str(error.value)


def test_not_a_dict() -> None:
    with pytest.raises(EncodingError, match="expected a dict"):
        EnvEncoding.from_dict([1, 2])


def test_gene_vector_and_normalization() -> None:
    encoding = EnvEncoding.from_dict(FULL)
    np.testing.assert_array_equal(encoding.gene_vector(), [1.5, 0.2, 0.6, 1.0, 2.0, 0.4, 0.8, 3.0])
    np.testing.assert_allclose(encoding.normalized_gene_vector(), encoding.gene_vector() / GENE_VECTOR_MAXIMA)
    np.testing.assert_array_equal(FLAT.gene_vector(), np.zeros(8))
    top = EnvEncoding.from_dict(
        {
            "roughness": 10,
            "stump_height": [5, 5],
            "gap_width": [10, 10],
            "step_height": [5, 5],
            "step_number": 9,
        }
    )
    np.testing.assert_array_equal(top.normalized_gene_vector(), np.ones(8))


def test_encodings_are_hashable_values() -> None:
    assert len({EnvEncoding.from_dict(FULL), EnvEncoding.from_dict(dict(FULL)), FLAT}) == 2


def test_stairs_always_carry_their_step_number() -> None:
    implicit = EnvEncoding.from_dict({"step_height": [0.2, 0.4]})
    assert implicit.step_number == 1
    assert implicit == EnvEncoding.from_dict({"step_height": [0.2, 0.4], "step_number": 1})
    assert implicit.to_dict()["step_number"] == 1
