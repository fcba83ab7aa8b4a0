"""Signal programmes a real net may ship that no street has: phases of hours, links that are never green.

SUMO's game nets switch their lights by hand (their phases last 10,000 s), and a guessed programme can leave
a link red in every phase; random traffic then queues at such a light until SUMO removes it, and the ego
with it. A cycle longer than a city's longest is scaled down to it (its short yellow and all-red phases
kept), and a link that is never green yields in every phase.
"""

from __future__ import annotations

import logging

log = logging.getLogger(__name__)

MAX_CYCLE_S = 90.0  # a common urban signal cycle (netconvert's guessed programmes run longer)
CLEARANCE_S = 6.0  # phases this short (yellow, all-red) keep their length
GREEN = set("gG")


def repair_signals(sumo) -> int:
    """Rewrite the running simulation's signal programmes in place; returns how many were changed."""
    tls, changed = sumo.trafficlight, 0
    for tl in tls.getIDList():
        for logic in tls.getAllProgramLogics(tl):
            phases = list(logic.phases)
            if not phases:
                continue
            never = {i for i in range(len(phases[0].state)) if not any(p.state[i] in GREEN for p in phases)}
            scale = min(1.0, MAX_CYCLE_S / sum(p.duration for p in phases))
            fixed = [_phase(sumo, p, never, scale) for p in phases]
            if all(f.duration == p.duration and f.state == p.state for f, p in zip(fixed, phases, strict=True)):
                continue
            tls.setProgramLogic(tl, tls.Logic(logic.programID, logic.type, logic.currentPhaseIndex, fixed,
                                              logic.subParameter))
            tls.setPhase(tl, tls.getPhase(tl))  # the phase running now restarts with its new length
            changed += 1
    if changed:
        log.info("signals: %d programmes had cycles over %.0f s or links never green; repaired", changed,
                 MAX_CYCLE_S)
    return changed


def _phase(sumo, p, never: set[int], scale: float):
    """The phase scaled by `scale` unless it is a clearance phase, with the never-green links yielding ('g')."""
    state = "".join("g" if i in never else s for i, s in enumerate(p.state))
    duration = p.duration if p.duration <= CLEARANCE_S or scale == 1.0 else max(p.duration * scale, CLEARANCE_S)
    return sumo.trafficlight.Phase(duration, state, min(p.minDur, duration), min(p.maxDur, duration), p.next, p.name)
