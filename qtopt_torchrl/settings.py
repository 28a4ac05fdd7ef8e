"""The config's values: the rules a key's value is checked by, and the dataclasses of the blocks that have one.

A key is stated once: a block with a dataclass (``cem``, ``search``, ``stabilizers``: ``BLOCKS``) states each of its
keys as a field, with its type, its default and its rule (``setting``), and its relations in ``__post_init__``; every
other key's rule is an entry of ``config.SCHEMA``, its default in ``conf/``. ``tests/test_config.py`` checks that every
key of ``conf/`` is one or the other (or named in ``config.CHECKED_ELSEWHERE``), and that ``conf/config.yaml``
writes the dataclasses' defaults.

Torch-free: ``config.validate`` checks a config, these blocks included, before torch is imported. The dataclasses
are re-exported from where their parts live (``modules.cem``, ``modules.search``, ``objectives.stabilizers``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import ClassVar

from omegaconf import DictConfig, OmegaConf

from qtopt_torchrl.errors import ConfigError


class Rule:
    """What a key's value must be: ``problem(value)`` says how a value fails (``None``: it does not); ``note`` says
    why or what the value means, after the message."""

    note: str | None = None

    def problem(self, value) -> str | None:
        raise NotImplementedError

    def message(self, key: str, value) -> str | None:
        """``key=value <problem> (<note>)``, the one line naming the key, or ``None`` for a good value."""
        problem = self.problem(value)
        if problem is None:
            return None
        return f"{key}={value!r} {problem}" + (f" ({self.note})" if self.note else "")


class Int(Rule):
    """An integer key (``bool`` is not one) in ``[low, high]``; ``None`` allowed with ``null=True``."""

    def __init__(self, low: int | None = None, high: int | None = None, null: bool = False, note: str | None = None):
        self.low, self.high, self.null, self.note = low, high, null, note

    def problem(self, value) -> str | None:
        if value is None and self.null:
            return None
        bounds = " and ".join(
            f"{op} {b}" for op, b in ((">=", self.low), ("<=", self.high)) if b is not None
        )
        wanted = f"an integer{' ' + bounds if bounds else ''}{' or null' if self.null else ''}"
        if isinstance(value, bool) or not isinstance(value, int):
            return f"must be {wanted}"
        if (self.low is not None and value < self.low) or (self.high is not None and value > self.high):
            return f"must be {wanted}"
        return None


class Float(Rule):
    """A finite number in a range; ``lo_open`` / ``hi_open`` exclude the ends; ``None`` with ``null``."""

    def __init__(self, low=None, high=None, lo_open=False, hi_open=False, null=False, note: str | None = None):
        self.low, self.high, self.lo_open, self.hi_open, self.null, self.note = low, high, lo_open, hi_open, null, note

    def _range(self) -> str:
        if self.low is not None and self.high is not None:
            return f" in {'(' if self.lo_open else '['}{self.low}, {self.high}{')' if self.hi_open else ']'}"
        if self.low is not None:
            return f" {'>' if self.lo_open else '>='} {self.low}"
        if self.high is not None:
            return f" {'<' if self.hi_open else '<='} {self.high}"
        return ""

    def problem(self, value) -> str | None:
        if value is None and self.null:
            return None
        wanted = f"a finite number{self._range()}{' or null' if self.null else ''}"
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            return f"must be {wanted}"
        lo_ok = self.low is None or (value > self.low if self.lo_open else value >= self.low)
        hi_ok = self.high is None or (value < self.high if self.hi_open else value <= self.high)
        return None if lo_ok and hi_ok else f"must be {wanted}"


class Bool(Rule):
    def __init__(self, note: str | None = None):
        self.note = note

    def problem(self, value) -> str | None:
        return None if isinstance(value, bool) else "must be true or false"


class Str(Rule):
    """A string (non-empty unless ``empty``); ``None`` allowed with ``null=True``."""

    def __init__(self, null: bool = False, empty: bool = False, note: str | None = None):
        self.null, self.empty, self.note = null, empty, note

    def problem(self, value) -> str | None:
        if value is None and self.null:
            return None
        if isinstance(value, str) and (value or self.empty):
            return None
        return f"must be a{'' if self.empty else ' non-empty'} string{' or null' if self.null else ''}"


class Choice(Rule):
    """One of ``allowed``, or of what ``Choice(names)`` returns, ``names`` a callable (a registry's names, read when
    a config is checked: ``reads_registry``)."""

    def __init__(self, *allowed, note: str | None = None):
        self.allowed, self.note = allowed, note

    @property
    def reads_registry(self) -> bool:
        return len(self.allowed) == 1 and callable(self.allowed[0])

    def problem(self, value) -> str | None:
        allowed = self.allowed[0]() if self.reads_registry else self.allowed
        return None if value in allowed else f"is not one of {', '.join(allowed)}"


class Sizes(Rule):
    """A non-empty list of positive integers (layer sizes)."""

    def __init__(self, note: str | None = None):
        self.note = note

    def problem(self, value) -> str | None:
        ok = isinstance(value, (list, tuple)) and len(value) > 0 and all(
            isinstance(h, int) and not isinstance(h, bool) and h > 0 for h in value
        )
        return None if ok else "must be positive integers"


def value_of(cfg: DictConfig, key: str):
    """``(present, value)`` of a dotted key of ``cfg``, resolved (a node as plain lists and dicts); one-line
    ``ConfigError`` for a value that must be set (``???``) or an interpolation that does not resolve."""
    parent, _, leaf = key.rpartition(".")
    node = OmegaConf.select(cfg, parent) if parent else cfg
    if not isinstance(node, DictConfig) or leaf not in node:
        return False, None
    if OmegaConf.is_missing(node, leaf):
        raise ConfigError(f"{key} must be set (it has no default): pass {key}=...")
    try:
        value = node[leaf]
    except Exception as err:  # noqa: BLE001  (an interpolation that does not resolve)
        raise ConfigError(f"{key} cannot be resolved ({type(err).__name__}: {str(err).splitlines()[0]})") from None
    return True, OmegaConf.to_container(value, resolve=True) if OmegaConf.is_config(value) else value


def setting(default, rule: Rule):
    """A field of a block's dataclass: its default and the rule its value is checked by (``Block``)."""
    return field(default=default, metadata={"rule": rule})


class Block:
    """A config block's dataclass (its subclasses are frozen dataclasses): ``block`` is its name in the config, each
    field a ``setting``. Building one checks every field by its rule, then (a subclass's ``__post_init__``, after
    ``super().__post_init__()``) the relations between them; a bad value is a ``ValueError`` naming the key."""

    block: ClassVar[str]

    def __post_init__(self):
        self.check_fields({f.name: getattr(self, f.name) for f in fields(self)})

    @classmethod
    def check_fields(cls, values: dict) -> None:
        """``ValueError`` for the first of ``values`` (by field name) that its field's rule refuses."""
        for f in fields(cls):
            if f.name in values:
                message = f.metadata["rule"].message(f"{cls.block}.{f.name}", values[f.name])
                if message:
                    raise ValueError(message)

    @classmethod
    def default(cls, name: str):
        return next(f.default for f in fields(cls) if f.name == name)

    @classmethod
    def _given(cls, cfg, written_only: bool = False) -> dict:
        node = OmegaConf.select(cfg, cls.block, default=None)
        if not node:
            return {}
        known = [f.name for f in fields(cls)]
        unknown = sorted(set(node) - set(known))
        if unknown:
            raise ConfigError(f"{cls.block}.{unknown[0]} is not a setting; known: {', '.join(known)}")
        return {key: value_of(cfg, f"{cls.block}.{key}")[1] for key in node
                if not (written_only and OmegaConf.is_interpolation(node, key))}

    @classmethod
    def of(cls, cfg):
        """The block of ``cfg`` (a composed config), its values resolved, with the defaults for a config that
        predates it or a key of it; a one-line ``ConfigError`` for an unknown key or a bad value."""
        given = cls._given(cfg)
        try:
            return cls(**given)
        except (TypeError, ValueError) as err:
            raise ConfigError(str(err)) from None

    @classmethod
    def check_written(cls, cfg) -> None:
        """Check the block's keys and the values written as they are, each by its field's rule, leaving out the
        interpolations (a resolver may read a registry, and import torch) and the relations: the rest of ``of``'s
        checks, for ``config.check_types``' pass before torch loads."""
        given = cls._given(cfg, written_only=True)
        try:
            cls.check_fields(given)
        except ValueError as err:
            raise ConfigError(str(err)) from None


REFITS = ("clipped", "raw")
OUTPUTS = ("best", "mean")
CEM_STARTS = ("centre", "proposal")


@dataclass(frozen=True)
class CEMConfig(Block):
    """CEM hyper-parameters (``cem`` in ``conf/config.yaml``; ``modules.cem``).

    Args:
        num_samples: candidate actions per state and iteration.
        num_elites: best candidates the Gaussian is refit to.
        num_iterations: sample-score-refit rounds.
        init_std: initial std in action-box units (1 = half the box width).
        std_floor: lower bound of the refit std (box units): no collapse, no NaN with one elite.
        refit: what the Gaussian is refit to: ``clipped``, the elites' actions (QT-Opt), or ``raw``, the elites'
            draws before the clip to the box. A raw mean may leave the box, so that most of the next round's
            draws land on the faces the critic favours: the search reaches a corner of an 8-D box (mean
            coordinate 0.96 at 64 / 8 / 4 against 0.85 clipped, ``tests/test_cem.py``), where the clipped refit's
            std shrinks before its mean gets there. Inside the box the two are the same search.
        output: what the search returns: ``best``, the best candidate scored in any round (QT-Opt), or ``mean``,
            the last round's elites' mean clipped to the box (scored once more). Where the critic is flat the mean
            of the elites stays near their centre rather than jumping to whichever draw the critic's noise favours;
            where it has a peak, the elites and their mean sit on it (a corner included, with ``refit=raw``).
        start: where the acting CEM's first Gaussian is centred: ``centre``, the box's centre (QT-Opt), or
            ``proposal``, each state's action of the target search's learned proposal (``search.kind=proposal``,
            ``modules.search.ProposalSearch``), which is then also one of the first round's candidates. The
            target's CEM (``search.kind=cem``) always starts at the centre.
    """

    block: ClassVar[str] = "cem"

    num_samples: int = setting(64, Int(1))
    num_elites: int = setting(6, Int(1))
    num_iterations: int = setting(2, Int(1))
    # (half-widths of the box: beyond 10 nearly every draw is clipped onto the box's faces, a search of its corners)
    init_std: float = setting(1.0, Float(0.0, 10.0, lo_open=True))
    # (a floor of a half-width or more keeps every round's Gaussian as wide as the box: the CEM never narrows)
    std_floor: float = setting(1e-2, Float(0.0, 1.0, lo_open=True, hi_open=True))
    refit: str = setting("clipped", Choice(*REFITS))
    output: str = setting("best", Choice(*OUTPUTS))
    start: str = setting("centre", Choice(*CEM_STARTS))

    def __post_init__(self):
        super().__post_init__()
        if self.num_elites > self.num_samples:
            raise ValueError(
                f"cem.num_elites ({self.num_elites}) must not exceed cem.num_samples ({self.num_samples})"
            )
        if self.std_floor >= self.init_std:
            raise ValueError(
                f"cem.std_floor={self.std_floor} must be below cem.init_std={self.init_std}: a floor at or above the "
                f"initial std keeps the CEM from narrowing its search; lower cem.std_floor "
                f"(default {self.default('std_floor')})"
            )


SEARCH_KINDS = ("cem", "memory", "proposal")
SEARCH_STARTS = ("uniform", "action")


@dataclass(frozen=True)
class SearchConfig(Block):
    """The target's maximiser (``search`` in ``conf/config.yaml``; ``modules.search``).

    Args:
        kind: ``cem`` (a fresh CEM, ``cem.*``, for every target) or ``memory`` (``MemorySearch``).
        local_samples: candidates drawn around the remembered action.
        local_std: their std, in half-widths of the box.
        uniform_samples: candidates drawn uniformly over the box.
        start: where the search of a transition starts before anything is remembered: ``uniform`` (a uniform draw)
            or ``action`` (the transition's own action: an action the data holds near ``s'``, so the search climbs
            from the data's support instead of from wherever the critic extrapolates).
        proposal_hidden: ``kind=proposal``: the proposal network's hidden layer sizes (ReLU).
        proposal_lr: ``kind=proposal``: its Adam learning rate (one step after each target search).

    With ``kind=proposal`` the local samples are drawn around the proposal's action, not around the remembered one.
    """

    block: ClassVar[str] = "search"

    kind: str = setting("cem", Choice(*SEARCH_KINDS))
    local_samples: int = setting(8, Int(0))
    local_std: float = setting(0.1, Float(0.0, 2.0, lo_open=True, note="half-widths of the box"))
    uniform_samples: int = setting(4, Int(0))
    start: str = setting("uniform", Choice(*SEARCH_STARTS))
    proposal_hidden: tuple[int, ...] = setting(
        (256, 256), Sizes(note="the proposal's hidden layer sizes, a non-empty list, e.g. [256, 256]"))
    proposal_lr: float = setting(1e-3, Float(0.0, lo_open=True, note="the proposal's Adam learning rate, e.g. 1e-3"))

    def __post_init__(self):
        super().__post_init__()
        if self.uniform_samples < 1 and self.start == "uniform":
            raise ValueError(f"search.uniform_samples={self.uniform_samples} must be >= 1 with search.start=uniform: "
                             f"a uniform draw starts the search of a transition with no remembered action")
        object.__setattr__(self, "proposal_hidden", tuple(self.proposal_hidden))

    @property
    def candidates(self) -> int:
        """Critic evaluations per next state: the remembered action, (``kind=proposal``) the proposal's, the local
        and the uniform samples."""
        return 1 + (self.kind == "proposal") + self.local_samples + self.uniform_samples


@dataclass(frozen=True)
class Stabilizers(Block):
    """``cfg.stabilizers`` (``objectives.stabilizers``: what each does), with its defaults (vanilla QT-Opt) for
    configs that predate it; ``Stabilizers.of(cfg)`` reads and checks the block."""

    block: ClassVar[str] = "stabilizers"

    target_noise: float = setting(0.0, Float(0.0))
    target_noise_clip: float = setting(0.5, Float(0.0))
    twin: bool = setting(False, Bool())
    n_step: int = setting(1, Int(1, note="1: one-step targets"))
    layer_norm: bool = setting(False, Bool())

    @property
    def in_loss(self) -> bool:
        """Whether any of them is on in the loss (anything but the critic's normalisation)."""
        return self.target_noise > 0 or self.twin or self.n_step > 1


# The blocks with a dataclass, by name: config.check_types checks each by building it.
BLOCKS = {cls.block: cls for cls in (CEMConfig, SearchConfig, Stabilizers)}
