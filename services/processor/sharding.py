"""Which processor serves which fleet: several processors split the fleets, none is served twice.

Two mechanisms, used together:

* **Static split** (what a user chooses): ``--fleet t0,t1`` names the fleets a processor serves,
  and ``--shard I/M`` keeps, of the fleets it sees (``--fleet '*'``), those with
  ``crc32(fleet) mod M == I`` — M processors with I = 0..M-1 split any set of fleets between them
  without talking to each other.
* **Claims** (what makes a mistake harmless): before serving a fleet a processor declares a
  liveliness token ``aerotwin/{fleet}/processor/claim/{rank}`` (rank = claim time in ns, then its
  session id and instance name) and looks at the fleet's tokens. The lowest rank alive serves the fleet; a processor
  that finds a lower rank than its own undeclares its token and leaves the fleet alone (one log
  line, counted in the heartbeat's ``fleets_refused``). Two processors started with overlapping
  fleets therefore never both answer one fleet: not its steps, not its map points, not its
  ``map/cloud`` queryable. When the serving processor dies its token vanishes and the next message
  of that fleet lets a refused processor claim it again (fail-over). A processor restarted under its
  own ``--instance`` name (the launcher's supervision) ignores the token its dead predecessor left.

Choosing M: one processor handles the steps of the sims whose CPU time it can match. On the 2-core
development machine a training step (paper LiDAR) costs the processor ~1.2–1.5 ms (decode, Kalman over
the block, novelty filter, maps; ``bench/loop.py`` prints ``cpu_ms_per_step_processor_N``), a sim
~0.6 ms and the trainer ~8–9 ms, so one processor keeps up with every sim one trainer can drive; use
M = ceil(N_sims × sim steps/s × processor ms per step / 1000 / 0.7) (70 % busy at most, so its queue
stays short) and never more processors than cores left after the sims and the trainer.
"""

from __future__ import annotations

import logging
import re
import threading
import time
import zlib

import zenoh

from aerotwin.bus_schema import keys

log = logging.getLogger(__name__)


def parse_shard(text: str) -> tuple[int, int]:
    """'I/M' -> (I, M) with 0 <= I < M; '' -> (0, 1) (every fleet)."""
    if not text:
        return 0, 1
    try:
        i, m = (int(x) for x in text.split("/"))
    except ValueError:
        raise ValueError(f"--shard {text!r}: expected I/M, e.g. 0/2") from None
    if not (m >= 1 and 0 <= i < m):
        raise ValueError(f"--shard {text!r}: needs 0 <= I < M")
    return i, m


def in_shard(fleet: str, shard: tuple[int, int]) -> bool:
    """The fleet falls into shard (I, M): crc32 of its name mod M is I (the same on every machine)."""
    i, m = shard
    return m == 1 or zlib.crc32(fleet.encode()) % m == i


class FleetClaims:
    """This processor's claims, one liveliness token per fleet it serves."""

    def __init__(self, session: zenoh.Session, instance: str = "", settle_s: float = 0.5):
        self.session, self.settle_s = session, settle_s
        self.zid = str(session.zid())
        self.instance = re.sub(r"[^A-Za-z0-9_.]", "_", instance)  # one key chunk; '-' separates the rank's parts
        self.tokens: dict[str, tuple[str, object]] = {}  # fleet -> (rank, token)
        self.refused: dict[str, float] = {}  # fleet -> when it was last found served by another processor
        self.lock = threading.Lock()

    def _rank(self) -> str:
        """Claim time in ns, session id, instance name: '{t:020d}-{zid}-{instance}' (one key chunk)."""
        return f"{time.time_ns():020d}-{self.zid}-{self.instance}"

    def _ranks(self, fleet: str) -> list[str]:
        """The fleet's live claims, lowest first, except a dead predecessor's: a claim of our own instance name
        from another session (this processor restarted after kill -9; its old token lives until the router's
        lease on the dead session runs out, ~10 s)."""
        out = []
        for reply in self.session.liveliness().get(keys.processor_claim(fleet, "*"), timeout=2.0):
            if reply.ok is not None:
                try:
                    rank = keys.parse_claim_key(str(reply.ok.key_expr))[1]
                except ValueError:
                    continue
                _, zid, inst = (rank.split("-", 2) + ["", ""])[:3]
                if self.instance and inst == self.instance and zid != self.zid:
                    continue
                out.append(rank)
        return sorted(out)

    def claim(self, fleet: str) -> bool:
        """True if this processor serves ``fleet`` (now or already); False if a live processor with a lower
        rank does. Blocks for ``settle_s`` the first time (the other claims must be heard)."""
        with self.lock:
            if fleet in self.tokens:
                return True
            if fleet in self.refused and time.monotonic() - self.refused[fleet] < 2.0:
                return False  # asked again only every 2 s (fail-over), not per message
            others = self._ranks(fleet)
            if others:
                return self._refuse(fleet, others[0])
            rank = self._rank()
            token = self.session.liveliness().declare_token(keys.processor_claim(fleet, rank))
            time.sleep(self.settle_s)  # a processor claiming at the same moment is heard by now
            ranks = self._ranks(fleet)
            if ranks and ranks[0] < rank:
                token.undeclare()
                return self._refuse(fleet, ranks[0])
            self.tokens[fleet] = (rank, token)
            self.refused.pop(fleet, None)
            log.info("fleet %s: claimed (rank %s)", fleet, rank)
            return True

    def _refuse(self, fleet: str, owner: str) -> bool:
        if fleet not in self.refused:
            log.warning("fleet %s is served by another processor (claim %s); not serving it", fleet, owner)
        self.refused[fleet] = time.monotonic()
        return False

    def close(self) -> None:
        with self.lock:
            for _, token in self.tokens.values():
                try:
                    token.undeclare()
                except Exception:  # the session is already closed
                    pass
            self.tokens.clear()
