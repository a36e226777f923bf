"""What people type → what the robot knows: object names, classes, simple commands.

``trash``, ``trash can``, ``the bin``, ``Trash_Can`` all mean the class
``trash_can``; ``trash_can#2`` (or ``trash can 2``) is one remembered instance.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

SYNONYMS: dict[str, str] = {
    "trash": "trash_can", "trash can": "trash_can", "trashcan": "trash_can", "bin": "trash_can", "rubbish bin": "trash_can",
    "garbage": "trash_can", "garbage can": "trash_can", "waste bin": "trash_can", "wastebasket": "trash_can", "dustbin": "trash_can",
    "bottle": "water_bottle", "water bottle": "water_bottle", "water": "water_bottle",
    "outlet": "power_outlet", "socket": "power_outlet", "power outlet": "power_outlet", "power socket": "power_outlet",
    "plug": "power_outlet", "electrical outlet": "power_outlet", "wall socket": "power_outlet",
    "robot": "robot", "the robot": "robot", "other robot": "robot", "turtlebot": "robot",
}


def normalise(text: str) -> str:
    t = text.strip().lower().replace("_", " ").replace("-", " ")
    t = re.sub(r"[.!?,;:]+$", "", t)
    t = re.sub(r"^(the|a|an|my|our)\s+", "", t)
    return re.sub(r"\s+", " ", t).strip()


def to_class(text: str, classes: list[str] | tuple[str, ...]) -> str | None:
    """The class ``text`` names, if any (its own name with spaces or underscores, or a synonym)."""
    t = normalise(text)
    for c in classes:
        if t == normalise(c):
            return c
    c = SYNONYMS.get(t)
    if c is not None and c in classes:
        return c
    # plural ("bottles") and a trailing "please"
    t2 = re.sub(r"\s+please$", "", t)
    if t2.endswith("s") and t2 != t:
        pass
    for cand in (t2, t2[:-1] if t2.endswith("s") else t2):
        if cand in SYNONYMS and SYNONYMS[cand] in classes:
            return SYNONYMS[cand]
        for c in classes:
            if cand == normalise(c):
                return c
    return None


def to_instance(text: str, names: list[str], classes: list[str] | tuple[str, ...]) -> str | None:
    """A remembered object's exact name: ``trash_can#2``, ``trash can #2``, ``trash 2``."""
    if text in names:
        return text
    m = re.match(r"^(.*?)\s*#?\s*(\d+)$", normalise(text))
    if not m:
        return None
    cls = to_class(m.group(1), classes) or m.group(1).replace(" ", "_")
    name = f"{cls}#{int(m.group(2))}"
    return name if name in names else None


@dataclass(frozen=True)
class Command:
    kind: str  # "goto" | "stop" | "explore"
    target: str | None = None  # the object words, as typed


_GOTO = re.compile(r"^(?:please\s+)?(?:(?:can|could|would) you\s+)?(?:go|drive|navigate|move|head|take me|bring me|get|come)\s+(?:over\s+)?(?:to(?:wards)?\s+|back to\s+)?(.+?)(?:\s+please)?$")
_FIND = re.compile(r"^(?:please\s+)?(?:find|look for|search for|where is|where's)\s+(.+?)(?:\s+please)?$")


def parse_command(text: str) -> Command | None:
    t = text.strip().lower()
    t = re.sub(r"[.!?]+$", "", t).strip()
    if not t:
        return None
    if re.match(r"^(please\s+)?(stop|halt|abort|cancel|freeze|stay)\b", t):
        return Command("stop")
    if re.match(r"^(please\s+)?(explore|map|start exploring|look around|map the room)\b", t):
        return Command("explore")
    m = _GOTO.match(t) or _FIND.match(t)
    if m:
        return Command("goto", m.group(1).strip())
    # a bare object name: "trash"
    return Command("goto", t)
