"""Receive-side fault injection: Bernoulli loss, fixed delay plus jitter, seeded per link.

Faults are applied where a message arrives, so the same model serves the in-process
transport and Zenoh (whose TCP links never lose a message). Each link, a (receiver,
key expression) pair, draws from its own ``numpy.random.default_rng`` seeded by the fault
seed and CRC-32 hashes of both names: a run is reproducible, and a link's draws do not
depend on what the other links carried.
"""

import zlib
from dataclasses import dataclass

import numpy as np

from sqp_formation.errors import ConfigError


@dataclass(frozen=True)
class FaultConfig:
    """What the network does to messages.

    Attributes
    ----------
    loss : probability that a message is dropped, per link and message, 0 <= loss < 1
    delay : fixed delay added to every delivered message (s), >= 0
    jitter : extra delay, uniform in [0, jitter] (s), >= 0; messages may overtake
    seed : seed of every link's random stream, >= 0
    kinds : key-expression kinds the faults apply to (``"plan"``: robot-to-robot traffic;
        the plant's own state and command links are left alone by default)
    """

    loss: float = 0.0
    delay: float = 0.0
    jitter: float = 0.0
    seed: int = 0
    kinds: tuple[str, ...] = ("plan",)

    def __post_init__(self):
        for name, value in (("loss", self.loss), ("delay", self.delay), ("jitter", self.jitter)):
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ConfigError(name, f"expected a number, got {value!r}")
            if not np.isfinite(value) or value < 0:
                raise ConfigError(name, f"must be finite and >= 0, got {value!r}")
        if self.loss >= 1.0:
            raise ConfigError("loss", f"must be < 1 (a probability), got {self.loss!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ConfigError("seed", f"must be a non-negative integer, got {self.seed!r}")

    @property
    def active(self) -> bool:
        """Whether any fault is injected."""
        return self.loss > 0 or self.delay > 0 or self.jitter > 0

    def applies(self, key: str) -> bool:
        """Whether messages on ``key`` (``sqp/<swarm>/<kind>/<robot>``) are faulted."""
        parts = key.split("/")
        return len(parts) >= 3 and parts[-2] in self.kinds


class LinkFaults:
    """The per-link random streams of one receiver.

    Parameters
    ----------
    config : the faults to draw
    receiver : the receiving endpoint's name (part of every link's seed)
    """

    def __init__(self, config: FaultConfig, receiver: str):
        self.config = config
        self.receiver = receiver
        self._rngs: dict[str, np.random.Generator] = {}

    def delivery_delay(self, key: str) -> float | None:
        """Delay (s) of the next message arriving on ``key``, or None when it is lost."""
        c = self.config
        if not c.active or not c.applies(key):
            return 0.0
        rng = self._rngs.get(key)
        if rng is None:
            seq = [c.seed, zlib.crc32(self.receiver.encode()), zlib.crc32(key.encode())]
            rng = self._rngs[key] = np.random.default_rng(seq)
        lost, extra = rng.random(2)  # two draws per message, whatever the settings
        if lost < c.loss:
            return None
        return c.delay + c.jitter * extra
