"""Configuration files: the agent, the estimators' tuning, and the order they apply in.

One schema for every file (``docs/configuration.md``), TOML:

- ``[agent]``: an agent document (:mod:`.anchors`: IMU, anchors, sensors with their spec,
  mounting, time offset and noise scale), the same schema as the anchor map on the wire;
- ``[tuning]``: fields of :class:`~lumenpose.fusion.config.FusionConfig` (its
  :data:`~lumenpose.fusion.config.TUNING`), e.g. ``gate_probability = 0.999``;
- in a ``--config`` file, flag defaults besides (top-level keys and ``[command]`` tables:
  :mod:`.cli`).

The site file (``--config``) describes the agent and the tuning; the calibration file
(``--calibration``, what ``lumenpose calibrate`` writes) is an overlay on both; the command
line's flags go over the two. In that order, each over the one before (:meth:`Settings.config`):

    defaults  <  --config  <  --calibration  <  flags

A calibration's ``[agents.<name>]`` tables are overlays for one agent each (a node serving
several, a log holding several), over its ``[agent]``.

An overlay's ``[agent]`` may be partial: its top-level fields replace the base's, ``imu``
field by field; its ``anchors`` replace the base's anchors of the same ``id`` (one the base
does not have is an error) and its ``sensors`` the fields of the base's sensor of the same
``kind`` (a ``spec`` as a whole, a ``body_T_sensor`` part by part: its rotation, its
``t_m``; a kind the base does not have is an error).
"""

from __future__ import annotations

import difflib
from dataclasses import dataclass, field
from typing import Any

import tomllib

from lumenpose.fusion.config import TUNING, FusionConfig, check_tuning
from lumenpose.sensors.errors import InputError, LumenposeError

from .anchors import agent_doc, config_from_doc, upgrade

#: the tables a configuration file reserves (not commands)
AGENT, TUNING_TABLE, AGENTS = "agent", "tuning", "agents"


class ConfigError(LumenposeError, ValueError):
    """A configuration file that is not one; the message names the file and the field."""


def read_toml(path) -> dict:
    """A TOML file's document; :class:`ConfigError` naming the file (and line) otherwise."""
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: {exc}") from None
    except OSError as exc:
        raise ConfigError(f"{path}: {exc.strerror or exc}") from None


def dumps(agent: dict | None = None, tuning: dict | None = None) -> str:
    """A configuration file's text: an ``[agent]`` document and a ``[tuning]`` table (what
    :meth:`Settings.load` reads back)."""
    import tomli_w

    doc = {}
    if agent is not None:
        doc[AGENT] = agent
    if tuning:
        doc[TUNING_TABLE] = tuning
    return tomli_w.dumps(doc)


def nearest(word: str, names) -> str:
    """`` (did you mean 'x'?)`` for the name in ``names`` closest to ``word``, or ''."""
    close = difflib.get_close_matches(word, list(names), n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""


def tuning_from(table, path: str) -> dict:
    """``[tuning]``: :func:`~lumenpose.fusion.config.check_tuning`'s, its
    :class:`ConfigError` naming ``path`` and the key (and the nearest field's name)."""
    if not isinstance(table, dict):
        raise ConfigError(f"{path}: [tuning] must be a table")
    for k in table:
        if k not in TUNING:
            raise ConfigError(f"{path}: tuning.{k}: not a tuning field{nearest(k, TUNING)}")
    try:
        return check_tuning(table)
    except InputError as exc:
        raise ConfigError(f"{path}: {exc}") from None


def _merge_list(base: list, over: list, key: str, where: str) -> list:
    """``base``'s entries with those of ``over`` with the same ``key`` merged in (a
    ``body_T_sensor`` part by part: :func:`_merge_mounting`)."""
    out = [dict(e) for e in base]
    at = {e.get(key): i for i, e in enumerate(out)}
    for j, e in enumerate(over):
        if not isinstance(e, dict) or key not in e:
            raise ConfigError(f"{where}[{j}]: an entry needs its {key}")
        if e[key] not in at:
            raise ConfigError(f"{where}[{j}]: {key} {e[key]!r} is not in the configuration")
        mine = out[at[e[key]]]
        bt = _merge_mounting(mine.get("body_T_sensor"), e.get("body_T_sensor"))
        mine.update(e)
        if bt is not None:
            mine["body_T_sensor"] = bt
    return out


def _merge_mounting(base, over):
    """A ``body_T_sensor`` with the parts ``over`` gives (its rotation, by either name, or
    its ``t_m``) replaced; the others the base's."""
    if not isinstance(over, dict) or not isinstance(base, dict):
        return over if over is not None else base
    out = dict(base)
    if "rpy_deg" in over or "q_wxyz" in over:
        out.pop("rpy_deg", None)
        out.pop("q_wxyz", None)
    return {**out, **over}


def overlay(base: dict, over: dict | None, where: str = "calibration: agent") -> dict:
    """The agent document ``base`` with the partial one ``over`` on it (module docstring);
    :class:`ConfigError` naming ``where`` and the field for an entry it cannot place."""
    if not over:
        return base
    if not isinstance(over, dict):
        raise ConfigError(f"{where}: must be a table")
    out = dict(upgrade(base))
    for k, v in over.items():
        if k == "version":
            continue
        if k == "anchors":
            out[k] = _merge_list(out.get(k, []), v, "id", f"{where}.anchors")
        elif k == "sensors":
            out[k] = _merge_list(out.get(k, []), v, "kind", f"{where}.sensors")
        elif k == "imu" and isinstance(v, dict) and isinstance(out.get("imu"), dict):
            out[k] = {**out["imu"], **v}
        else:
            out[k] = v
    return out


@dataclass(frozen=True)
class Settings:
    """What the files of one command line say (module docstring): the site's ``agent``
    (``[agent]`` of ``--config``; None: the command's own, e.g. the map an agent serves),
    the calibration's overlay on it (``[agent]`` of ``--calibration``) and on each named
    agent (its ``[agents.<name>]``), and the tuning (``[tuning]`` of ``--config``, then of
    ``--calibration``)."""

    agent: dict | None = None
    calibration: dict | None = None
    per_agent: dict = field(default_factory=dict)
    tuning: dict = field(default_factory=dict)
    sources: tuple[str, ...] = ()  # the files, for messages

    @classmethod
    def load(cls, config_path: str | None = None, calibration_path: str | None = None) -> Settings:
        """The settings of a ``--config`` and a ``--calibration`` file (either may be None)."""
        agent, calibration, per_agent, tuning, sources = None, None, {}, {}, []
        for path, is_calibration in ((config_path, False), (calibration_path, True)):
            if path is None:
                continue
            doc = read_toml(path)
            sources.append(str(path))
            if is_calibration:
                unknown = set(doc) - {AGENT, AGENTS, TUNING_TABLE}
                if unknown:
                    raise ConfigError(
                        f"{path}: a calibration holds [agent], [agents.<name>] and [tuning] "
                        f"only, got {', '.join(sorted(unknown))}"
                    )
                calibration = doc.get(AGENT)
                per_agent = doc.get(AGENTS, {})
                if not isinstance(per_agent, dict) or not all(
                    isinstance(v, dict) for v in per_agent.values()
                ):
                    raise ConfigError(f"{path}: [agents.<name>] must be tables, one per agent")
            elif AGENT in doc:
                agent = doc[AGENT]
                if not isinstance(agent, dict):
                    raise ConfigError(f"{path}: [agent] must be a table")
            tuning = {**tuning, **tuning_from(doc.get(TUNING_TABLE, {}), str(path))}
        return cls(agent, calibration, per_agent, tuning, tuple(sources))

    def doc(self, doc: dict | None = None, config_flags: dict | None = None,
            flags: dict | None = None, name: str | None = None) -> dict:  # fmt: skip
        """The agent document of a command line, unchecked: ``doc`` (None: the site's
        ``agent``), with the flag keys of ``--config`` (``config_flags``:
        :func:`flag_changes`), under the calibration (and agent ``name``'s own), then the
        command line's ``flags``."""
        base = self.agent if doc is None else doc
        if base is None:
            raise ConfigError("no agent: give a map, or an [agent] table in --config")
        try:
            merged = apply_flags(base, config_flags) if config_flags else upgrade(base)
            cal = self._calibration_name()
            merged = overlay(merged, self.calibration, f"{cal}: agent")
            if name in self.per_agent:
                merged = overlay(merged, self.per_agent[name], f"{cal}: agents.{name}")
            return apply_flags(merged, flags) if flags else merged
        except ConfigError:
            raise
        except (LumenposeError, KeyError, TypeError, ValueError) as exc:
            raise ConfigError(f"{' + '.join(self.sources) or 'the map'}: {exc}") from None

    def config(self, doc: dict | None = None, config_flags: dict | None = None,
               flags: dict | None = None, tuning: dict | None = None,
               name: str | None = None) -> FusionConfig:  # fmt: skip
        """:meth:`doc`'s configuration, with the files' tuning over ``tuning`` (the
        command's own); :class:`ConfigError` naming the files and the field."""
        merged = self.doc(doc, config_flags, flags, name)
        try:
            return config_from_doc(merged, tuning={**(tuning or {}), **self.tuning})
        except LumenposeError as exc:
            files = " + ".join(self.sources) or "the map"
            msg = str(exc).removeprefix("anchors: malformed map (").removesuffix(")")
            raise ConfigError(f"{files}: {msg}") from None

    def apply(self, config: FusionConfig) -> FusionConfig:
        """A command's own configuration (a uSD log's: :func:`lumenpose.fusion.crazyflie.
        log_config`) under the calibration and the files' tuning."""
        if self.calibration is None and not self.per_agent and not self.tuning:
            return config
        return self.config(agent_doc(config), tuning=config.tuning())

    def _calibration_name(self) -> str:
        has = self.calibration is not None or self.per_agent
        return self.sources[-1] if has and self.sources else "calibration"


def apply_flags(doc: dict, flags: dict[str, Any]) -> dict:
    """The agent document with the command line's changes (:func:`flag_changes`): ``imu``,
    ``imu_semantics``, ``anchors`` (whole), and the main sensor's (``sensors[0]``):
    ``kind`` (another kind starts from its defaults), ``sensor_model`` (a file: its
    ``spec``), ``body_T_sensor`` (the parts given), ``time_offset_s``,
    ``estimate_time_offset``."""
    from lumenpose.sensors import registry

    from .anchors import load_sensor_model

    out = dict(upgrade(doc))
    for k in ("imu", "imu_semantics", "anchors"):
        if k in flags:
            out[k] = flags[k]
    sensors = [dict(e) for e in out.get("sensors", [])] or [{"kind": flags.get("kind", "ccd")}]
    main = sensors[0]
    if "kind" in flags and flags["kind"] != main.get("kind"):
        main = {"kind": flags["kind"]}
    if "sensor_model" in flags:
        kind = main.get("kind")
        main["spec"] = registry.spec_doc(kind, load_sensor_model(flags["sensor_model"], kind))
    if "body_T_sensor" in flags:
        main["body_T_sensor"] = _merge_mounting(main.get("body_T_sensor"), flags["body_T_sensor"])
    for k in ("time_offset_s", "estimate_time_offset"):
        if k in flags:
            main[k] = flags[k]
    out["sensors"] = [main, *sensors[1:]]
    return out


#: the flags that describe an agent (by argparse ``dest``): over the files (module docstring)
AGENT_FLAGS = ("sensor", "layout", "imu", "imu_semantics", "sensor_model", "body_t_sensor",
               "body_rpy_sensor_deg", "time_offset_ms", "estimate_time_offset")  # fmt: skip


def flag_changes(values: dict) -> dict:
    """The agent-document changes (:func:`apply_flags`) of the agent flags in ``values``
    (``dest -> value``; None or absent: not given): ``--sensor``, ``--layout FILE``,
    ``--imu NAME|FILE``, ``--imu-semantics``, ``--sensor-model FILE``, ``--body-t-sensor``,
    ``--body-rpy-sensor-deg``, ``--time-offset-ms``, ``--estimate-time-offset``."""
    from lumenpose.sensors.agent import MAX_TIME_OFFSET_S
    from lumenpose.sensors.layouts import load_layout

    from .anchors import load_imu

    v = values.get
    out: dict = {}
    if v("sensor") is not None:
        out["kind"] = v("sensor")
    if v("layout") is not None:
        out["anchors"] = load_layout(v("layout")).entries()
    if v("imu") is not None:
        from dataclasses import asdict

        out["imu"] = asdict(load_imu(v("imu")))
    if v("imu_semantics") is not None:
        out["imu_semantics"] = v("imu_semantics")
    if v("sensor_model") is not None:
        out["sensor_model"] = v("sensor_model")
    bt = {}
    if v("body_rpy_sensor_deg") is not None:
        bt["rpy_deg"] = [float(x) for x in v("body_rpy_sensor_deg")]
    if v("body_t_sensor") is not None:
        bt["t_m"] = [float(x) for x in v("body_t_sensor")]
    if bt:
        out["body_T_sensor"] = bt
    ms = v("time_offset_ms")
    if ms is not None:
        if abs(ms) > 1e3 * MAX_TIME_OFFSET_S:
            raise ConfigError(
                f"--time-offset-ms: {ms:g} ms is beyond {1e3 * MAX_TIME_OFFSET_S:g} ms"
            )
        out["time_offset_s"] = ms * 1e-3
    if v("estimate_time_offset"):
        out["estimate_time_offset"] = True
    return out


def from_args(args) -> tuple[Settings, dict, dict]:
    """``(settings, config_flags, flags)`` of a parsed command line (:mod:`.cli`):
    its ``--config`` and ``--calibration`` files, and the agent flags (:data:`AGENT_FLAGS`)
    the config file set and the command line gave, as :func:`flag_changes`."""
    settings = Settings.load(getattr(args, "config", None), getattr(args, "calibration", None))
    in_file = getattr(args, "flags_in_config", {})
    on_line = getattr(args, "flags_on_line", vars(args))
    pick = lambda d: {k: v for k, v in d.items() if k in AGENT_FLAGS}  # noqa: E731
    return settings, flag_changes(pick(in_file)), flag_changes(pick(on_line))
