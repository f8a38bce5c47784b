"""The label set of a stream: case-insensitive names and aliases, fixed keys, rename, merge."""

from __future__ import annotations

import pytest

from app.errors import Conflict, NotFound
from app.services.labelset import PALETTE, LabelSet
from oscl_core.exceptions import InvalidInputError


def _set() -> LabelSet:
    return LabelSet.parse(
        [
            {"name": "Car", "aliases": ["auto", "CAR"], "key": 3, "colour": "#FF0000"},
            {"name": "Tram", "key": 1},
            {"name": "Cyclist"},
        ]
    )


def test_names_and_aliases_resolve_in_any_case_to_the_canonical_name() -> None:
    s = _set()
    assert [s.resolve(t) for t in ("car", " CAR ", "Auto", "tram", "cyclist", "bus")] == [
        "Car",
        "Car",
        "Car",
        "Tram",
        "Cyclist",
        None,
    ]
    # An alias equal to the name (in another case) is dropped; the colour is normalised.
    assert s.labels[0].aliases == ("auto",)
    assert s.labels[0].colour == "#ff0000"
    assert s.mapping(["car", "Car", "auto", "Tram", "bus"]) == {"car": "Car", "auto": "Car"}


def test_an_open_set_grows_with_the_lowest_free_key_and_a_closed_one_refuses() -> None:
    s = _set().grown("Pedestrian").grown("pedestrian").grown("van")
    assert [(d.name, d.key) for d in s.labels[3:]] == [("Pedestrian", 2), ("van", 4)]
    assert s.labels[3].colour == PALETTE[3]
    assert _set().grown("car") == _set()  # known already: the same set
    closed = LabelSet(_set().labels, closed=True)
    assert closed.canonical("AUTO") == "Car"
    with pytest.raises(InvalidInputError, match="'bus' is not in this stream's label set"):
        closed.canonical("bus")
    with pytest.raises(InvalidInputError):
        closed.grown("bus")
    # Only nine keys: the tenth label has none.
    many = LabelSet()
    for i in range(10):
        many = many.grown(f"l{i}")
    assert [d.key for d in many.labels] == [1, 2, 3, 4, 5, 6, 7, 8, 9, None]


@pytest.mark.parametrize(
    ("labels", "problem"),
    [
        ([{"name": "a"}, {"name": "A"}], "names both"),
        ([{"name": "a", "aliases": ["b"]}, {"name": "B"}], "names both"),
        ([{"name": "a", "key": 1}, {"name": "b", "key": 1}], "key 1 is given to both"),
        ([{"name": "a", "key": 0}], "1–9"),
        ([{"name": "a", "key": True}], "1–9"),
        ([{"name": "a", "colour": "red"}], "#rrggbb"),
        ([{"name": " "}], "non-empty"),
        ([{"name": "a\x00b"}], "control character"),
        ([{"name": "x" * 201}], "at most 200"),
    ],
)
def test_a_bad_set_is_refused_naming_the_problem(
    labels: list[dict[str, object]], problem: str
) -> None:
    with pytest.raises(InvalidInputError, match=problem):
        LabelSet.parse(labels)


def test_rename_keeps_key_and_colour_and_the_old_name_as_an_alias() -> None:
    s = _set().renamed("auto", "Vehicle")
    d = s.labels[0]
    assert (d.name, d.aliases, d.key, d.colour) == ("Vehicle", ("auto", "Car"), 3, "#ff0000")
    assert s.resolve("car") == "Vehicle"
    assert _set().renamed("car", "CAR").labels[0].name == "CAR"  # a change of case only
    with pytest.raises(Conflict, match="merge"):
        _set().renamed("car", "tram")
    with pytest.raises(NotFound):
        _set().renamed("bus", "x")


def test_merge_folds_the_source_into_the_target() -> None:
    s = _set().merged("cyclist", "tram")
    assert [d.name for d in s.labels] == ["Car", "Tram"]
    assert s.labels[1].aliases == ("Cyclist",)
    assert s.resolve("CYCLIST") == "Tram"
    # The target keeps its key; one without a key takes the source's.
    assert _set().merged("car", "cyclist").labels[1].key == 3
    with pytest.raises(Conflict, match="one label already"):
        _set().merged("auto", "car")


def test_the_stored_form_round_trips() -> None:
    s = LabelSet(_set().labels, closed=True)
    assert LabelSet.from_json(s.to_json()) == s
    assert LabelSet.from_json(None) == LabelSet()
