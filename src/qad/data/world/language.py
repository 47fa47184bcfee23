"""Instructions of the built-in world, written from a route's description (rooms, turns, landmarks, stop).

A :class:`Route` says what a path does; the writers turn it into R2R-, RxR-, REVERIE- and SOON-style
text with many templates, synonyms and clause orders. Turn words come from heading changes
(positive = clockwise = right, the simulator's convention).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from . import vocab


@dataclass
class Leg:
    """The part of a route inside one room (or on the stairs).

    ``enter_turn``: how the route turns as it comes in (None for the start room); ``turn``: a turn made
    inside it; ``landmarks``: (object name, side) passed on the way, side ``left``/``right``/``ahead``;
    ``stairs``: ``up``/``down`` for a staircase leg; ``steps``: edges walked inside it; ``again``: the
    previous leg was in a room of the same kind.
    """

    room: str
    enter_turn: str | None = None
    turn: str | None = None
    landmarks: list[tuple[str, str]] = field(default_factory=list)
    stairs: str | None = None
    steps: int = 0
    again: bool = False


@dataclass
class Stop:
    """Where a route ends: ``kind`` is ``object`` (next to ``name``), ``room``, ``doorway`` (of ``room``)
    or ``stairs`` (``name`` = top/bottom)."""

    kind: str
    room: str
    name: str = ""


@dataclass
class Route:
    orient: str | None
    legs: list[Leg]
    stop: Stop
    start_view: list[str] = field(default_factory=list)  # objects in front of the start heading


def turn_word(delta: float, start: bool = False) -> str | None:
    """``left``/``right``/``slight left``/``sharp right``/``around`` (start only) for a heading change."""
    deg = math.degrees(delta)
    side = "right" if deg > 0 else "left"
    mag = abs(deg)
    if mag < 25:
        return None
    if mag < 60:
        return f"slight {side}"
    if mag < 135:
        return side
    return "around" if start else f"sharp {side}"


def side_word(rel: float) -> str | None:
    """Side of an object at relative bearing ``rel`` (radians, + = right): left/right/ahead, None behind."""
    deg = math.degrees(rel)
    if abs(deg) <= 30:
        return "ahead"
    if abs(deg) >= 150:
        return None
    return "right" if deg > 0 else "left"


def article(phrase: str) -> str:
    return ("an " if phrase[:1] in "aeiou" else "a ") + phrase


class Writer:
    """Random phrase choices from one generator (deterministic for its seed)."""

    def __init__(self, rng: np.random.Generator):
        self.rng = rng

    def pick(self, options):
        return options[int(self.rng.integers(len(options)))]

    def chance(self, p: float) -> bool:
        return bool(self.rng.random() < p)

    def room(self, kind: str) -> str:
        return self.pick(vocab.ROOM_WORDS.get(kind, (kind,)))

    def obj(self, name: str) -> str:
        return self.pick(vocab.OBJECT_WORDS.get(name, (name.replace("#", " "),)))

    # ------------------------------------------------------------------ clauses (imperative, lower case)
    def turn(self, word: str) -> str:
        if word == "around":
            return self.pick(
                (
                    "turn around",
                    "turn all the way around",
                    "turn around to face the other way",
                    "turn back",
                    "face the opposite direction",
                )
            )
        kind, _, side = word.rpartition(" ")
        if kind == "slight":
            return self.pick(
                (f"bear {side}", f"veer {side}", f"turn slightly {side}", f"go slightly {side}", f"curve {side}")
            )
        if kind == "sharp":
            return self.pick(
                (f"make a sharp {side}", f"turn sharply {side}", f"take a hard {side}", f"turn hard {side}")
            )
        return self.pick(
            (f"turn {side}", f"make a {side}", f"take a {side}", f"go {side}", f"turn to your {side}", f"hang a {side}")
        )

    def forward(self) -> str:
        return self.pick(
            (
                "walk forward",
                "go straight ahead",
                "walk straight",
                "head straight",
                "move forward",
                "go forward",
                "walk ahead",
            )
        )

    def exit(self, kind: str) -> str:
        r = self.room(kind)
        return self.pick(
            (
                f"exit the {r}",
                f"leave the {r}",
                f"walk out of the {r}",
                f"go out of the {r}",
                f"head out of the {r}",
                f"step out of the {r}",
            )
        )

    def enter(self, kind: str, turn: str | None, again: bool = False) -> str:
        r = self.pick(("next ", "other ", "second ")) + self.room(kind) if again else self.room(kind)
        if turn and turn != "around":
            t = turn.replace("sharp ", "").replace("slight ", "slightly ")
            side = t.split()[-1]
            return self.pick(
                (
                    f"turn {t} into the {r}",
                    f"go {t} into the {r}",
                    f"enter the {r} on your {side}",
                    f"take a {side} into the {r}",
                    f"head {t} into the {r}",
                )
            )
        if kind == "hallway":
            return self.pick((f"go into the {r}", f"step into the {r}", f"walk out into the {r}", f"enter the {r}"))
        return self.pick(
            (
                f"enter the {r}",
                f"walk into the {r}",
                f"go into the {r}",
                f"head into the {r}",
                f"go through the doorway into the {r}",
                f"continue into the {r}",
                f"walk through the door into the {r}",
            )
        )

    def through(self, kind: str) -> str:
        r = self.room(kind)
        if kind == "hallway":
            return self.pick((f"walk down the {r}", f"go along the {r}", f"follow the {r}", f"continue down the {r}"))
        return self.pick(
            (
                f"walk through the {r}",
                f"go across the {r}",
                f"cross the {r}",
                f"continue through the {r}",
                f"walk across the {r}",
            )
        )

    def passing(self, name: str, side: str) -> str:
        o = self.obj(name)
        if side == "ahead":
            return self.pick(
                (f"walk towards the {o}", f"head toward the {o}", f"go straight to the {o}", f"walk up to the {o}")
            )
        return self.pick(
            (
                f"walk past the {o} on your {side}",
                f"pass the {o} on your {side}",
                f"go past the {o}",
                f"keep the {o} on your {side}",
                f"walk by the {o}",
                f"pass the {o}",
            )
        )

    def stairs(self, way: str) -> str:
        if way == "up":
            return self.pick(
                (
                    "go up the stairs",
                    "walk up the stairs",
                    "climb the stairs",
                    "take the stairs up",
                    "head upstairs",
                    "walk up the staircase",
                )
            )
        return self.pick(
            (
                "go down the stairs",
                "walk down the stairs",
                "take the stairs down",
                "head downstairs",
                "descend the stairs",
                "walk down the staircase",
            )
        )

    def stop(self, stop: Stop, room_too: bool = True) -> str:
        r = self.room(stop.room)
        if stop.kind == "object":
            o = self.obj(stop.name)
            clause = self.pick(
                (
                    f"stop next to the {o}",
                    f"wait by the {o}",
                    f"stop in front of the {o}",
                    f"stop when you reach the {o}",
                    f"stand beside the {o}",
                    f"wait near the {o}",
                    f"stop at the {o}",
                    f"wait next to the {o}",
                )
            )
            return clause + (f" in the {r}" if room_too and self.chance(0.2) else "")
        if stop.kind == "doorway":
            return self.pick(
                (
                    f"stop in the doorway of the {r}",
                    f"wait in the doorway to the {r}",
                    f"stop at the entrance to the {r}",
                    f"wait at the door of the {r}",
                )
            )
        if stop.kind == "stairs":
            if stop.name == "top":
                return self.pick(
                    (
                        "stop at the top of the stairs",
                        "wait at the top of the staircase",
                        "stop once you reach the top of the stairs",
                    )
                )
            if stop.name == "bottom":
                return self.pick(
                    (
                        "stop at the bottom of the stairs",
                        "wait at the foot of the stairs",
                        "stop at the foot of the staircase",
                    )
                )
            return self.pick(("stop halfway up the stairs", "wait on the middle of the staircase"))
        return self.pick(
            (
                f"stop in the {r}",
                f"wait inside the {r}",
                f"stop once you are in the {r}",
                f"stop just inside the {r}",
                f"wait in the {r}",
                f"stop in the middle of the {r}",
            )
        )

    # ------------------------------------------------------------------ sentences
    def sentences(self, clauses: list[str], merge: float = 0.5, casual: float = 0.08) -> str:
        """Join clauses into sentences (pairs joined by 'and' / ', then'), capitalised, with full stops;
        with probability ``casual`` all in lower case without the last full stop, as people type."""
        out, k = [], 0
        while k < len(clauses):
            text = clauses[k]
            if k + 1 < len(clauses) and self.chance(merge):
                text += self.pick((" and ", ", then ", " and then ", ", and ")) + clauses[k + 1]
                k += 1
            out.append(text[0].upper() + text[1:] + ".")
            k += 1
        text = " ".join(out)
        return text.lower().rstrip(".") if self.chance(casual) else text


def _leg_clauses(w: Writer, leg: Leg, detail: float) -> list[str]:
    """Clauses for a leg after the first; ``detail`` in [0, 1] is how likely landmarks and turns are told."""
    if leg.stairs:
        return [w.stairs(leg.stairs)]
    out = [w.enter(leg.room, leg.enter_turn, leg.again)]
    for name, side in leg.landmarks[:1]:
        if w.chance(detail):
            out.append(w.passing(name, side))
    if leg.turn and w.chance(0.4 + detail / 2):
        out.append(w.turn(leg.turn))
    return out


def _start_clauses(w: Writer, route: Route, style: str, detail: float) -> list[str]:
    clauses = []
    if route.orient:
        clauses.append(w.turn(route.orient))
    elif route.start_view and w.chance(0.3):
        clauses.append(f"with the {w.obj(route.start_view[0])} in front of you, {w.forward()}")
    first, inside = route.legs[0], []
    for name, side in first.landmarks[:1]:
        if w.chance(detail):
            inside.append(w.passing(name, side))
    if first.turn and w.chance(0.4 + detail / 2):
        inside.append(w.turn(first.turn))
    leaving = [w.exit(first.room)] if len(route.legs) > 1 and (style != "brief" or w.chance(0.5)) else []
    clauses += leaving + inside if w.chance(0.5) else inside + leaving
    return clauses or [w.forward()]


def r2r_instruction(route: Route, w: Writer, style: str) -> str:
    """One R2R-style instruction; ``style`` is ``detailed``, ``brief`` or ``landmark``."""
    detail = {"detailed": 0.7, "brief": 0.1, "landmark": 0.6}[style]
    clauses = _start_clauses(w, route, style, detail)
    legs = route.legs
    for k, leg in enumerate(legs[1:], 1):
        middle = k < len(legs) - 1
        if style == "brief" and middle and not leg.stairs:
            clauses.append(w.through(leg.room) if w.chance(0.5) else w.enter(leg.room, leg.enter_turn, leg.again))
        elif style == "landmark" and leg.landmarks and not leg.stairs and w.chance(0.5):
            o = w.obj(leg.landmarks[0][0])
            after = w.turn(leg.turn) if leg.turn else (w.through(leg.room) if middle else w.forward())
            clauses.append(w.enter(leg.room, leg.enter_turn, leg.again))
            clauses.append(
                w.pick(
                    (
                        f"after passing the {o}, {after}",
                        f"{after} once you pass the {o}",
                        f"when you reach the {o}, {after}",
                    )
                )
            )
        else:
            clauses += _leg_clauses(w, leg, detail)
    if style == "landmark" and route.stop.kind == "object" and len(legs) > 1 and w.chance(0.5):
        stop = w.stop(route.stop, room_too=False)
        stop = w.pick(
            (
                f"once you are in the {w.room(route.stop.room)}, {stop}",
                f"{stop} once you get to the {w.room(route.stop.room)}",
            )
        )
    else:
        stop = w.stop(route.stop)
    clauses.append(stop)
    return w.sentences(clauses, merge={"detailed": 0.35, "brief": 0.7, "landmark": 0.45}[style])


def r2r_instructions(route: Route, rng: np.random.Generator, n: int = 3) -> list[str]:
    """``n`` different R2R-style instructions for one route, in different styles."""
    w = Writer(rng)
    styles = ["detailed", "brief", "landmark"]
    rng.shuffle(styles)
    out: list[str] = []
    for k in range(n):
        for _ in range(8):
            text = r2r_instruction(route, w, styles[k % 3])
            if text not in out:
                break
        out.append(text)
    return out


def rxr_instruction(route: Route, rng: np.random.Generator) -> str:
    """A long RxR-style instruction: where you start, every leg with what you see, and the goal."""
    w = Writer(rng)
    start = w.room(route.legs[0].room)
    opening = w.pick((f"you are starting in the {start}", f"you begin in a {start}", f"you are in the {start}"))
    if route.start_view:
        opening += w.pick(
            (f", facing the {w.obj(route.start_view[0])}", f" with the {w.obj(route.start_view[0])} in front of you")
        )
    clauses = [opening]
    if route.orient:
        clauses.append(w.turn(route.orient))
    for k, leg in enumerate(route.legs):
        if leg.stairs:
            clauses.append(w.stairs(leg.stairs) + w.pick((" all the way", " to the next floor", "")))
            continue
        if k == 0:
            clauses.append(w.forward() + w.pick((" a few steps", "", " for a moment")))
        else:
            clauses.append(w.enter(leg.room, leg.enter_turn, leg.again))
            if leg.steps > 1:
                clauses.append(w.through(leg.room) if k < len(route.legs) - 1 else w.forward())
        for name, side in leg.landmarks[:2]:
            clauses.append(
                w.passing(name, side)
                if w.chance(0.6) or side == "ahead"
                else f"you will see the {w.obj(name)} on your {side}"
            )
        if leg.turn:
            clauses.append(w.turn(leg.turn))
    clauses.append(w.stop(route.stop))
    ending = w.pick(
        (
            "That is your destination.",
            "This is the end of the route.",
            "You're done.",
            "That's where you stop.",
            "You have reached your goal.",
        )
    )
    return w.sentences(clauses, merge=0.5, casual=0.0) + " " + ending


@dataclass
class Target:
    """A REVERIE/SOON target object and how to tell it apart: ``relation``/``anchor`` (e.g. above, sink),
    the room (its kind, a distinguishing phrase, floor), other objects in the room, neighbouring rooms."""

    name: str
    room: str
    room_phrase: str  # e.g. " with the desk" or " next to the kitchen" (may be empty)
    floor: int | None  # None in one-floor houses
    relation: str | None = None
    anchor: str | None = None
    room_objects: list[str] = field(default_factory=list)
    neighbours: list[str] = field(default_factory=list)
    near: str | None = None


def _object_phrase(w: Writer, t: Target) -> str:
    text = f"the {w.obj(t.name)}"
    if t.relation and t.anchor:
        text += f" {w.pick(vocab.RELATION_WORDS[t.relation])} the {w.obj(t.anchor)}"
    elif t.near:
        text += f" {w.pick(('near', 'by', 'close to'))} the {w.obj(t.near)}"
    return text


def _room_phrase(w: Writer, t: Target) -> str:
    text = f"the {w.room(t.room)}{t.room_phrase}"
    if t.floor is not None and (t.room_phrase == "" or w.chance(0.5)):
        text += " " + w.pick(vocab.FLOOR_WORDS[t.floor])
    return text


def reverie_instructions(t: Target, rng: np.random.Generator, n: int = 3) -> list[str]:
    """Short REVERIE-style goal instructions: go to a room and do something to an object there."""
    w = Writer(rng)
    chores = vocab.CHORES.get(t.name, vocab.DEFAULT_CHORES)
    out: list[str] = []
    for _ in range(n * 8):
        chore, obj, room = w.pick(chores), _object_phrase(w, t), _room_phrase(w, t)
        go = w.pick(("go to", "walk to", "head to", "go into", "find"))
        text = w.pick(
            (
                f"{go} {room} and {chore} {obj}",
                f"{chore} {obj} in {room}",
                f"in {room}, {chore} {obj}",
                f"please {chore} {obj} in {room}",
                f"{go} {room}, then {chore} {obj}",
                f"there is {article(obj[len('the ') :])} in {room}; {chore} it",
            )
        )
        text = text[0].upper() + text[1:]
        if text not in out:
            out.append(text)
        if len(out) == n:
            break
    return out


def soon_instruction(t: Target, rng: np.random.Generator) -> str:
    """A SOON-style full description: the object, its room and that room's surroundings."""
    w = Writer(rng)
    parts = [
        w.pick(("I want you to find", "Please find", "Look for", "Find", "Go and find"))
        + " "
        + _object_phrase(w, t)
        + "."
    ]
    parts.append(w.pick(("It is in ", "It can be found in ", "You will find it in ")) + _room_phrase(w, t) + ".")
    others = [o for o in t.room_objects if o != t.name][:3]
    if others:
        names = [article(w.obj(o)) for o in others]
        listed = f"{', '.join(names[:-1])} and {names[-1]}" if len(names) > 1 else names[0]
        parts.append(
            w.pick(
                (
                    f"The {w.room(t.room)} also has {listed}.",
                    f"In that room there is {listed}.",
                    f"Around it you can see {listed}.",
                )
            )
        )
    if t.neighbours:
        near = " and the ".join(w.room(r) for r in t.neighbours[:2])
        parts.append(
            w.pick(
                (f"The room is next to the {near}.", f"It opens onto the {near}.", f"Next to this room is the {near}.")
            )
        )
    if t.near and t.relation:
        parts.append(f"The {w.obj(t.name)} is close to the {w.obj(t.near)}.")
    return " ".join(parts)
