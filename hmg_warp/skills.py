"""Skill planning: precedence and concurrency constraints -> a DAG -> layers of skills.

The paper's recipe: concurrency pairs (skills that must start together) are reduced to
precedence by merging each concurrent set into one node; the precedence pairs between nodes
form a DAG; iteration i executes the nodes with no remaining predecessor. A cycle, a
precedence inside a concurrent set, or an end-effector with two skills in one layer is
rejected with an error that names the skills.

    >>> skill_layers({"pick_l": "left_hand", "pick_r": "right_hand", "place_l": "left_hand",
    ...               "place_r": "right_hand"},
    ...              precedence=[("pick_l", "place_l"), ("pick_r", "place_r")],
    ...              concurrency=[("pick_l", "pick_r"), ("place_l", "place_r")])
    [['pick_l', 'pick_r'], ['place_l', 'place_r']]
"""

from __future__ import annotations

__all__ = ["SkillGraphError", "skill_layers"]


class SkillGraphError(ValueError):
    """Skill constraints that admit no schedule; the message names the skills."""


def skill_layers(skills: dict[str, str], precedence=(), concurrency=()) -> list[list[str]]:
    """Layers of skill names (each in ``skills``' order): ``skills`` maps name -> end-effector;
    ``precedence`` (a, b): a finishes before b starts; ``concurrency`` (a, b): start together."""
    names = list(skills)
    order = {n: i for i, n in enumerate(names)}
    for kind, pairs in (("precedence", precedence), ("concurrency", concurrency)):
        for a, b in pairs:
            for s in (a, b):
                if s not in order:
                    raise SkillGraphError(f"{kind} ({a}, {b}): unknown skill {s!r}; skills are {names}")
    # Concurrent sets (union-find), each a node of the DAG.
    parent = {n: n for n in names}

    def root(n):
        while parent[n] != n:
            parent[n] = parent[parent[n]]
            n = parent[n]
        return n

    for a, b in concurrency:
        ra, rb = root(a), root(b)
        if ra != rb:
            parent[max(ra, rb, key=order.get)] = min(ra, rb, key=order.get)
    group = {n: root(n) for n in names}
    nodes = sorted(set(group.values()), key=order.get)
    members = {g: [n for n in names if group[n] == g] for g in nodes}
    succ = {g: set() for g in nodes}
    indeg = {g: 0 for g in nodes}
    for a, b in precedence:
        ga, gb = group[a], group[b]
        if ga == gb:
            raise SkillGraphError(f"precedence ({a}, {b}) contradicts concurrency: both start together "
                                  f"(concurrent set {members[ga]})")
        if gb not in succ[ga]:
            succ[ga].add(gb)
            indeg[gb] += 1
    layers, ready = [], [g for g in nodes if indeg[g] == 0]
    done = 0
    while ready:
        layer = sorted((n for g in ready for n in members[g]), key=order.get)
        eefs = {}
        for n in layer:
            if skills[n] in eefs:
                raise SkillGraphError(f"end-effector {skills[n]!r} has two skills in one layer: {eefs[skills[n]]!r} "
                                      f"and {n!r}; add a precedence between them")
            eefs[skills[n]] = n
        layers.append(layer)
        done += len(ready)
        nxt = []
        for g in ready:
            for h in succ[g]:
                indeg[h] -= 1
                if indeg[h] == 0:
                    nxt.append(h)
        ready = sorted(nxt, key=order.get)
    if done < len(nodes):
        stuck = [n for g in nodes if indeg[g] > 0 for n in members[g]]
        raise SkillGraphError(f"precedence has a cycle through {stuck}")
    return layers
