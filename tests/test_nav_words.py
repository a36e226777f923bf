"""What users type: object words, synonyms, instances, commands."""

from __future__ import annotations

import pytest

from robotd.navigation.words import parse_command, to_class, to_instance

CLASSES = ["water_bottle", "power_outlet", "robot", "trash_can"]


@pytest.mark.parametrize("text,cls", [
    ("trash", "trash_can"), ("trash can", "trash_can"), ("the bin", "trash_can"), ("Trash_Can", "trash_can"),
    ("bottle", "water_bottle"), ("water bottle", "water_bottle"), ("outlet", "power_outlet"), ("socket", "power_outlet"),
    ("power outlet", "power_outlet"), ("robot", "robot"), ("bins", "trash_can"), ("unicorn", None),
])
def test_words_to_classes(text, cls):
    assert to_class(text, CLASSES) == cls


def test_a_synonym_for_a_class_the_model_does_not_know_is_not_accepted():
    assert to_class("trash", ["robot"]) is None


def test_instances_by_name_or_spoken():
    names = ["trash_can#1", "trash_can#2", "robot#1"]
    assert to_instance("trash_can#2", names, CLASSES) == "trash_can#2"
    assert to_instance("trash can 2", names, CLASSES) == "trash_can#2"
    assert to_instance("bin #1", names, CLASSES) == "trash_can#1"
    assert to_instance("trash can 3", names, CLASSES) is None
    assert to_instance("trash", names, CLASSES) is None


@pytest.mark.parametrize("text,kind,target", [
    ("go to the trash can", "goto", "the trash can"), ("Drive to the bin please", "goto", "the bin"),
    ("trash", "goto", "trash"), ("find the bottle", "goto", "the bottle"), ("where is the robot?", "goto", "the robot"),
    ("stop", "stop", None), ("Stop!", "stop", None), ("explore", "explore", None), ("explore the room", "explore", None),
])
def test_commands(text, kind, target):
    c = parse_command(text)
    assert c.kind == kind and c.target == target
    if target:
        assert to_class(c.target, CLASSES) is not None


def test_empty_command_is_none():
    assert parse_command("   ") is None
