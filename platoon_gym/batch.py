"""A batch of platoons: the arrays every shell (single env, vector env, SB3
adapter, batched rollout) steps with the one compiled step (:mod:`platoon_gym.kernel`).

Storage, batch first, in blocks whose rows the schema names:

* ``state`` (STATE_FIELDS, batch, trucks): position, gap, spacing error,
  speed, acceleration, commanded and applied input;
* ``memory`` (the leading MEMORY_ROWS the batch needs, batch, trucks): the
  acceleration at the start of the last step and 1 - exp(-dt/tau); with links
  that delay or lose, each link's delay in steps and transition probabilities,
  the V2V message each follower holds and its link's state (:mod:`platoon_gym.comm`,
  :func:`platoon_gym.schema.memory_rows`);
* ``messages`` (depth, SENT, batch, trucks): the messages each truck sent over
  the last ``depth`` steps, a ring buffer as deep as the longest V2V delay needs
  (none where no link delays or loses);
* ``trucks`` (TRUCK_PARAMETERS, batch, trucks): the realised parameters; where every
  row's links get the same parameters, all but the links', which the batch then holds once
  (``link_parameters``, :func:`platoon_gym.schema.truck_parameter_rows`);
* ``platoon`` (PLATOON_FIELDS, batch): the leader's controller output, its
  reference speed, the last disturbance, the leader's gains, the loss model
  and the sensor noise;
* ``counters`` (kernel.COUNTERS, batch), integers: steps taken, the next
  switching instant of w, whether the row steps, its random stream;
* the leader's exact transitions (batch, 2, 4, 5: dynamics.leader_transition_into), and each row's
  disturbance table and switching instants.

Named views (``batch.speed``, ``batch.tau``, ...) read rows of the blocks.

Held arrays. A caller may be handed views of ``state`` and ``trucks`` (the
vector env's infos do it, :meth:`publish`). From then on the batch never
writes into those blocks again: the next step writes another state block, and
a reset first copies the block it changes (copy on write). The other blocks
come from a :class:`~platoon_gym.buffers.BufferPool`, which recycles a block
only once no array that sees it is left; a new parameter block is such a
recycled block with only the rows reset since it was in use copied in
(:class:`~platoon_gym.buffers.RowTrackedCopies`). Nothing a caller holds is
ever overwritten, and nothing is copied while nobody holds a view.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from platoon_gym import dynamics, kernel, reset_kernel
from platoon_gym.buffers import BufferPool, RowTrackedCopies
from platoon_gym.leader import LeaderGains
from platoon_gym.params import PlatoonParams, RealisedRows
from platoon_gym.scenarios import TABLE_ROWS, Disturbance
from platoon_gym.schema import (LINK_PARAMETER_NAMES, NOISY_MEASUREMENTS, PLATOON_FIELDS, SENT, STATE_FIELD_NAMES,
                                 TRUCK_PARAMETER_NAMES, memory_rows, truck_parameter_rows)


_NO_NOISE = np.zeros(len(NOISY_MEASUREMENTS))  # writable: numba compiles read-only arguments anew
_NO_STREAMS = np.zeros(0, dtype=np.int64)  # the rows draw nothing while stepping


def row_index(rows: np.ndarray) -> np.ndarray | slice:
    """``rows`` (int array) as an index of the batch axis: a slice for one row, which numpy
    reads and writes through several times faster than an index array (the single env
    resets one row)."""
    if rows.size == 1:
        row = int(rows[0])
        return slice(row, row + 1)
    return rows


class PlatoonBatch:
    """State and parameters of ``n_platoons`` platoons of ``n_trucks`` trucks."""

    def __init__(self, n_platoons: int, n_trucks: int, dt: float, leader_saturation: str = "total",
                 message_depth: int = 1, links: bool = True,
                 link_parameters: np.ndarray | None = None) -> None:
        """``links``: whether a row may have links that delay or lose messages (``message_depth``
        messages deep); without, the batch holds none of their memory rows, and a reset of a
        row that needs them raises ValueError.
        ``link_parameters``: (LINK_PARAMETER_NAMES, n_trucks), the links' parameters of
        every row (for ideal links only; a reset of a row with other values raises
        ValueError); None: each row's own, in the parameter block."""
        shape = (n_platoons, n_trucks)
        self.n_platoons, self.n_trucks, self.dt = n_platoons, n_trucks, float(dt)
        self.leader_saturation = leader_saturation
        self.mode = dynamics.LEADER_SATURATION_CODES[leader_saturation]
        self.memory = np.zeros((memory_rows(links), *shape))
        self.messages = np.zeros((int(message_depth) if links else 0, len(SENT), *shape))
        if link_parameters is not None:
            if links:
                raise ValueError("link_parameters: a batch whose links can delay or lose holds each row's own")
            link_parameters = np.array(link_parameters, dtype=np.float64)  # a read-only copy of its own
            if link_parameters.shape != (len(LINK_PARAMETER_NAMES), n_trucks):
                raise ValueError(f"link_parameters must have shape ({len(LINK_PARAMETER_NAMES)}, {n_trucks}), "
                                 f"got {link_parameters.shape}")
            link_parameters.flags.writeable = False
        self.link_parameters = link_parameters
        # what the reset compares against, writable (numba compiles read-only arguments anew)
        self._link_argument = np.zeros((0, n_trucks)) if link_parameters is None else link_parameters.copy()
        n_state, n_parameters = len(STATE_FIELD_NAMES), truck_parameter_rows(link_parameters is None)
        if n_platoons == 1:
            # the single env copies its state and parameters into each step's info: in one block,
            # with a row of zeros after them (ideal links' message ages), they are one copy, not three
            self._joint = np.zeros((n_state + n_parameters + 1, *shape))
            self.state, self.trucks = self._joint[:n_state], self._joint[n_state:-1]
            self.trucks[...] = 1.0
        else:
            self._joint = None
            self.state, self.trucks = np.zeros((n_state, *shape)), np.ones((n_parameters, *shape))
        self.platoon = np.zeros((len(PLATOON_FIELDS), n_platoons))
        self.counters = np.zeros((len(kernel.COUNTERS), n_platoons), dtype=np.int64)
        self.counters[kernel.ACTIVE] = 1
        self.leader = np.zeros((n_platoons, 2, 4, dynamics.STORED_TRANSITION_COLUMNS))
        self.leader[..., :3] = np.eye(4)[:, 1:]  # the identity (its first column is implied)
        # int16 holds every truck index (n_trucks <= 1000) in a quarter of int64's memory
        self.permutation = np.tile(np.arange(n_trucks, dtype=np.int16), (n_platoons, 1))
        self.has_params = np.zeros(n_platoons, dtype=bool)
        self.w_table = np.zeros((len(TABLE_ROWS), n_platoons, 1))
        self.w_count = np.zeros((2, n_platoons), dtype=np.int64)
        self.switch_times = np.full((n_platoons, 1), np.inf)  # sorted, padded with +inf
        self._published = {"state": False, "trucks": False}
        self._pool = BufferPool()
        self._trucks_copies, self._trucks_generation = RowTrackedCopies(), 0
        #: counts the replacements of every block but ``state`` (whose users hold on to them)
        self.layout_version = 0
        self._disturbance: list[Disturbance | None] = [None] * n_platoons  # each row's, as compiled into its tables
        self._first_switch = np.zeros(n_platoons, dtype=np.int64)
        self.memory[kernel.ONE_MINUS_E] = dynamics.one_minus_decay(self.trucks[kernel.TAU], self.dt)
        self.params = ParamsView(self)

    # --- held arrays ---------------------------------------------------------------------------

    def publish(self, block: str) -> np.ndarray:
        """The block "state" or "trucks", which the caller may now hold: the batch will
        not write into it again."""
        self._published[block] = True
        return getattr(self, block)

    def next_state_block(self) -> np.ndarray:
        """Where the next step writes: the current state block, or a new one once it was published."""
        if self._published["state"]:
            self._published["state"] = False
            return self._pool.empty(self.state.shape)
        return self.state

    def _writable(self, block: str) -> np.ndarray:
        if self._published[block]:
            self._published[block] = False
            if block == "trucks":  # changed only where rows reset: a recycled copy needs only the rows since
                self.trucks = self._trucks_copies.copy(self.trucks, self._trucks_generation)
                self._trucks_generation += 1
            else:
                setattr(self, block, self._pool.copy(getattr(self, block)))
            self.layout_version += 1
        return getattr(self, block)

    def joint_rows(self) -> np.ndarray | None:
        """A batch of one platoon: its state rows, parameter rows and a row of zeros, (fields,
        trucks), one view, while the state and parameter blocks are the ones made with it (a
        published block is replaced, and a copy of the batch holds separate arrays); else None."""
        joint = self._joint
        if joint is None or self.state.base is not joint or self.trucks.base is not joint:
            return None
        return joint[:, 0]

    @property
    def step_count(self) -> np.ndarray:
        return self.counters[kernel.STEP_COUNT]

    @property
    def active(self) -> np.ndarray:
        """1 where a row steps, 0 where it is frozen (batched rollouts freeze the rows whose
        episode ended); write through it: ``batch.active[rows] = 0``."""
        return self.counters[kernel.ACTIVE]

    @property
    def gains(self) -> np.ndarray:
        """The leader gains (k1, k2, k3) per platoon, (batch, 3) (a copy)."""
        return self.platoon[[kernel.K1, kernel.K2, kernel.K3]].T

    @property
    def time(self) -> np.ndarray:
        """t_k = k dt [s] per platoon (a product, so it never drifts)."""
        return self.step_count * self.dt

    # --- reset -------------------------------------------------------------------------------

    def set_rows(self, rows: np.ndarray, realised: RealisedRows, v_ref: np.ndarray,
                 disturbances: Disturbance | Sequence[Disturbance], initial_spacing_error: np.ndarray,
                 loss_model: int = 0, noise_std: np.ndarray | None = None,
                 streams: np.ndarray | None = None) -> None:  # fmt: skip
        """Start ``rows`` at equilibrium at V0 (plus the given spacing errors [m], (len(rows), m)),
        each with its disturbance (or one for all),
        with a loss model (index in schema.LOSS_MODELS) and sensor noise stds
        (schema.NOISY_MEASUREMENTS) for all of them, and each row's random stream
        (int64 seeds; None: the rows draw nothing while stepping)."""
        rows = np.asarray(rows, dtype=np.int64)
        noise = _NO_NOISE if noise_std is None else np.asarray(noise_std, dtype=np.float64)
        start = reset_kernel.start_rows_parallel if reset_kernel.threaded(rows.size) else reset_kernel.start_rows
        start(rows, realised.values, realised.gains, realised.permutation, v_ref, initial_spacing_error,
              int(loss_model), noise, _NO_STREAMS if streams is None else streams,
              *self.begin_reset(rows, disturbances))  # fmt: skip

    def begin_reset(self, rows: np.ndarray, disturbances: Disturbance | Sequence[Disturbance]) -> tuple:
        """Make ready a reset of ``rows`` (int64): the state and parameter blocks it writes
        (copies of the published ones), the rows' disturbance tables. Returns the batch's
        arguments of ``platoon_gym.reset_kernel.start_rows`` (its last ones, from ``state``),
        which starts the rows."""
        state, trucks = self._writable("state"), self._writable("trucks")
        self._trucks_copies.written(self._trucks_generation, rows)
        self._set_disturbances(rows, disturbances)
        return (state, self.memory, self.messages, trucks, self.platoon, self.counters, self.leader, self.permutation,
                self.has_params, self._first_switch, self.dt, self._link_argument)

    def _set_disturbances(self, rows: np.ndarray, disturbances: Disturbance | Sequence[Disturbance]) -> None:
        """Each row's disturbance table and switching instants (kept when a row gets the
        disturbance it already holds), and its first instant after t = 0 (where the start
        puts the row's switching pointer)."""
        held = self._disturbance
        if isinstance(disturbances, Disturbance):  # one for every row
            fresh = [(row, disturbances) for row in rows.tolist() if held[row] is not disturbances]
        else:
            fresh = [(row, d) for row, d in zip(rows.tolist(), disturbances) if held[row] is not d]
        if fresh:
            width = max(d.table[0].shape[1] for _, d in fresh)
            if width > self.w_table.shape[2]:
                grown = np.zeros((len(TABLE_ROWS), self.n_platoons, width))
                grown[..., : self.w_table.shape[2]] = self.w_table
                self.w_table = grown
                self.layout_version += 1
            depth = max(d.switching_times.size for _, d in fresh) + 1  # +1: a +inf sentinel after the last
            if depth > self.switch_times.shape[1]:
                grown = np.full((self.n_platoons, depth), np.inf)
                grown[:, : self.switch_times.shape[1]] = self.switch_times
                self.switch_times = grown
                self.layout_version += 1
            eps = kernel.BOUNDARY_TOLERANCE * self.dt
            for row, d in fresh:
                (table, counts), times = d.table, d.switching_times
                self.w_table[:, row, : table.shape[1]] = table
                self.w_table[:, row, table.shape[1]:] = 0.0
                self.w_count[:, row] = counts
                self.switch_times[row, : times.size] = times
                self.switch_times[row, times.size:] = np.inf
                self._first_switch[row] = int(np.count_nonzero(times <= eps))  # instants at t = 0 are behind
                held[row] = d

    # --- views -------------------------------------------------------------------------------

    def field(self, name: str) -> np.ndarray:
        """A named row of a block, (batch, trucks) or (batch,): a state field, a truck
        parameter or a platoon field."""
        if name in STATE_FIELD_NAMES:
            return self.state[STATE_FIELD_NAMES.index(name)]
        if name in TRUCK_PARAMETER_NAMES:
            k = TRUCK_PARAMETER_NAMES.index(name)
            if k >= self.trucks.shape[0]:  # held once: every row's, read-only
                return np.broadcast_to(self.link_parameters[k - self.trucks.shape[0]], self.state.shape[1:])
            return self.trucks[k]
        if name in PLATOON_FIELDS:
            return self.platoon[PLATOON_FIELDS.index(name)]
        raise AttributeError(f"PlatoonBatch has no field {name!r}")

    def __getattr__(self, name: str) -> np.ndarray:
        if name.startswith("_") or name in ("state", "memory", "trucks", "platoon", "counters"):
            raise AttributeError(name)
        return self.field(name)

    def __getstate__(self) -> dict:
        return {**self.__dict__, "_published": {"state": False, "trucks": False}}  # a copy holds its own arrays


class ParamsView:
    """``batch.params[row]``: the realised :class:`PlatoonParams` of a platoon (None
    before its first reset), rebuilt from the batch's arrays on demand."""

    def __init__(self, batch: PlatoonBatch) -> None:
        self._batch = batch

    def __len__(self) -> int:
        return self._batch.n_platoons

    def __getitem__(self, row: int) -> PlatoonParams | None:
        b = self._batch
        if not b.has_params[row]:
            return None
        values = {name: b.field(name)[row].copy() for name in TRUCK_PARAMETER_NAMES}
        gains = b.platoon[[kernel.K1, kernel.K2, kernel.K3], row].tolist()
        return PlatoonParams(values=values, v_ref=float(b.platoon[kernel.V_REF, row]),
                             leader_gains=LeaderGains(*gains), leader_saturation=b.leader_saturation,
                             permutation=b.permutation[row].astype(np.int64))  # fmt: skip
