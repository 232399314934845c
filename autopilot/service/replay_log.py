"""What the autopilot writes into its ``.tlog`` so that ``lauv-replay`` can run the run again.

A tlog already holds every sensor frame the autopilot received (HIL_SENSOR, HIL_GPS,
DISTANCE_SENSOR, with the truth), every actuator frame it sent (HIL_ACTUATOR_CONTROLS: thrust,
yaw torque, depth, the armed flag) and the estimate it reported. What the navigator's filter
further depends on and no message carried is written as **tlog-only records**: MAVLink packets
from the autopilot's system id and component ``MAV_COMP_ID_LOG`` (155) that are written to the
tlog and never sent on any link:

- the **header**, once at start, before any other record of the run: a STATUSTEXT (severity
  DEBUG, chunked as any long STATUSTEXT: id 1, chunk_seq 0, 1, ...) whose text is
  ``LAUV-REPLAY `` + a JSON object: ``format`` (1), ``seed`` (the entropy of the filter's
  ``numpy.random.SeedSequence``: the ``--seed`` given, or the fresh entropy drawn), ``map`` (the
  ``--map`` spec as given), ``map_sha256`` (:func:`map_digest`, so a replay can tell it has the
  same grid), ``sysid``, ``lockstep``, ``params`` (how many parameter records follow) and
  ``pf_threads`` (the particle filter's thread count: above 65,536 particles its reductions are
  chunked by it, and the last bits of a sum depend on the chunking);
- right after it, one **PARAM_VALUE** per parameter: the values in force at start (defaults,
  stored values and command-line overrides together);
- one PARAM_VALUE each time a parameter changes (a ground station's PARAM_SET), written before
  anything reacts to the change. The table stores REAL32 values rounded to float32 and INT32
  values as integers (:meth:`ParamSpec.normalise`), so PARAM_VALUE's float32 carries every value
  exactly.

Every MAVLink reader takes these for what they are (``mavlogdump.py`` prints them); only
``lauv-replay`` gives them a meaning. Ground stations never see them.
"""

from __future__ import annotations

import hashlib
import json
import logging
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from autopilot.service.params import PARAM_ID_LEN, ParamTable
from autopilot.service.telemetry import statustexts
from autopilot.service.tlog import TlogWriter
from mission.bathymetry import BathymetryMap

log = logging.getLogger(__name__)

FORMAT = 1
RECORD_COMPONENT = mavlink.MAV_COMP_ID_LOG  # 155: the autopilot's logger, never a link's sender
HEADER_PREFIX = "LAUV-REPLAY "
HEADER_TEXT_ID = 1  # the STATUSTEXT id of the header's chunks
_CHUNK = 50  # STATUSTEXT.text


class ReplayLogError(ValueError):
    """A header that cannot be read (the message says what is wrong)."""


@dataclass(frozen=True, kw_only=True)
class ReplayHeader:
    seed_entropy: int
    map_spec: str
    map_sha256: str
    sysid: int
    lockstep: bool
    param_count: int
    pf_threads: int
    format: int = FORMAT

    def text(self) -> str:
        body = json.dumps(
            {"format": self.format, "seed": self.seed_entropy, "map": self.map_spec, "map_sha256": self.map_sha256,
             "sysid": self.sysid, "lockstep": self.lockstep, "params": self.param_count,
             "pf_threads": self.pf_threads},
            separators=(",", ":"), ensure_ascii=True,  # STATUSTEXT is ASCII; a path may not be
        )
        text = HEADER_PREFIX + body
        # A text of exactly n x 50 characters has no shorter last chunk to end it (readers then
        # wait for a timeout, mission.statustext): one trailing space, which JSON ignores.
        return text + " " if len(text) % _CHUNK == 0 else text

    @classmethod
    def parse(cls, text: str) -> ReplayHeader:
        if not text.startswith(HEADER_PREFIX):
            raise ReplayLogError("not a replay header")
        try:
            d = json.loads(text[len(HEADER_PREFIX):])
        except json.JSONDecodeError as exc:
            raise ReplayLogError(f"replay header is not JSON ({exc.msg})") from None
        if not isinstance(d, dict) or d.get("format") != FORMAT:
            raise ReplayLogError(f"replay header format {d.get('format') if isinstance(d, dict) else d!r} "
                                 f"is not {FORMAT}")
        try:
            return cls(seed_entropy=int(d["seed"]), map_spec=str(d["map"]), map_sha256=str(d["map_sha256"]),
                       sysid=int(d["sysid"]), lockstep=bool(d["lockstep"]), param_count=int(d["params"]),
                       pf_threads=int(d["pf_threads"]))
        except (KeyError, TypeError, ValueError) as exc:
            raise ReplayLogError(f"replay header lacks or garbles {exc}") from None


def map_digest(bathymetry: BathymetryMap) -> str:
    """SHA-256 (hex, 16 digits) of what the filter uses of a map: the grid, its cell and origin, the
    georeference. The name and the file it came from do not count (a copy of the file is the same map)."""
    h = hashlib.sha256()
    g = bathymetry.georef
    h.update(repr((bathymetry.shape, float(bathymetry.cell_m), float(bathymetry.east0_m), float(bathymetry.north0_m),
                   str(g.crs), float(g.false_east_m), float(g.false_north_m))).encode())
    h.update(np.ascontiguousarray(bathymetry.depth_m, dtype=np.float64).tobytes())
    return h.hexdigest()[:16]


def pf_thread_count() -> int:
    """The fast filter backend's thread count (1 without numba: the numpy backend does not chunk)."""
    try:
        from autopilot.pf_kernels import thread_count  # imports numba: only when it is there
    except ImportError:
        return 1
    return thread_count()


def param_value_message(table: ParamTable, name: str) -> mavlink.MAVLink_message:
    spec = table.spec(name)
    return mavlink.MAVLink_param_value_message(
        param_id=name.encode("ascii")[:PARAM_ID_LEN], param_value=float(table[name]), param_type=int(spec.kind),
        param_count=table.count, param_index=table.index_of(name),
    )


class ReplayRecorder:
    """Writes the records above into the service's tlog (packed as component 155, never sent)."""

    def __init__(self, tlog: TlogWriter, *, sysid: int) -> None:
        self._tlog = tlog
        self._mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=RECORD_COMPONENT)
        self._sysid = sysid

    def _write(self, msg: mavlink.MAVLink_message) -> None:
        self._tlog.write(bytes(msg.pack(self._mav)))

    def start(self, *, seed_sequence: np.random.SeedSequence, map_spec: str, bathymetry: BathymetryMap,
              lockstep: bool, params: ParamTable) -> ReplayHeader:
        """The header and the parameters at start; the first records of the run."""
        header = ReplayHeader(
            seed_entropy=int(seed_sequence.entropy), map_spec=str(map_spec), map_sha256=map_digest(bathymetry),
            sysid=self._sysid, lockstep=lockstep, param_count=params.count, pf_threads=pf_thread_count(),
        )
        for msg in statustexts(mavlink.MAV_SEVERITY_DEBUG, header.text(), HEADER_TEXT_ID):
            self._write(msg)
        for spec in params.specs:
            self._write(param_value_message(params, spec.name))
        return header

    def param_changed(self, params: ParamTable, name: str) -> None:
        self._write(param_value_message(params, name))
