"""The one step of a batch of platoons, compiled with numba.

:func:`step` takes the normalised actions of every controlled follower and
advances every platoon of a batch by one control period: actions -> commands
(:mod:`platoon_gym.actions`) -> saturation and the exact truck and leader
steps, through the disturbance's switching instants
(:mod:`platoon_gym.dynamics`, :mod:`platoon_gym.scenarios`) -> what each
follower receives by V2V (:mod:`platoon_gym.comm`) -> reward terms and end
flags (:mod:`platoon_gym.rewards`) -> the observation
(:data:`platoon_gym.schema.OBSERVATION_COLUMNS`). Every env, vector env,
batched rollout and SB3 adapter runs this function and no other; the tests
check it against an independent numpy/scipy oracle (tests/oracle.py).

It works row by row (one platoon at a time, all its phases at once, so a row
stays in cache), on the blocks of :class:`platoon_gym.batch.PlatoonBatch`:
``state`` (STATE_FIELDS, batch, trucks), ``trucks`` (TRUCK_PARAMETERS, batch,
trucks), ``memory`` (the leading schema.MEMORY_ROWS, batch, trucks) and
``platoon`` (PLATOON_FIELDS, batch).
It reads the state block ``previous`` and writes ``state``: the same block
(stepped in place), or a new one when the caller has published the old one.
"""

from __future__ import annotations

import math

import numpy as np
from numba import prange

from platoon_gym import block_table, comm, dynamics, rewards, schema
from platoon_gym._jit import inline, jit, parallel_jit, step_jit
from platoon_gym.actions import action_to_command
from platoon_gym.scenarios import disturbance_at

# Block rows, looked up by name in the schema.
POSITION, GAP, ERROR, SPEED, ACCELERATION, COMMANDED, APPLIED = (
    schema.STATE_FIELD_NAMES.index(name)
    for name in ("position", "gap", "spacing_error", "speed", "acceleration", "u_commanded", "u_applied"))
ACC_BEFORE = schema.MEMORY_ROWS.index("acceleration_before")
TAU, H, R, LENGTH, U_MIN, U_MAX = (schema.TRUCK_PARAMETER_NAMES.index(name)
                                   for name in ("tau", "h", "r", "L", "u_min", "u_max"))
#: The memory row 1 - exp(-dt/tau), from which the ZOH coefficients follow.
ONE_MINUS_E = schema.MEMORY_ROWS.index("one_minus_decay")
LEADER_COMMAND, V_REF, DISTURBANCE, K1, K2, K3 = (
    schema.PLATOON_FIELDS.index(name) for name in ("leader_command", "v_ref", "disturbance", "leader_k1",
                                                   "leader_k2", "leader_k3"))
#: Rows of the integer ``counters`` block (batch,): steps taken, the next switching instant
#: of w, whether the row steps (1) or is frozen (0), whether its leader transition is the
#: one of its current leader (1), whether its steps draw random numbers (lost messages,
#: sensor noise: platoon_gym.comm), the state of its stream (the bits of a uint64), and
#: whether its V2V is ideal (comm.relays).
COUNTERS = ("step_count", "switch_next", "active", "leader_ready", "draws", "stream", "ideal_v2v")
STEP_COUNT, SWITCH_NEXT, ACTIVE, LEADER_READY, DRAWS, STREAM, IDEAL_V2V = range(len(COUNTERS))
#: Rows of ``flags``.
FLAGS = ("collision", "leader_diverged", "terminated", "truncated")
COLLIDED, DIVERGED, TERMINATED, TRUNCATED = range(len(FLAGS))
N_TERMS = len(rewards.REWARD_TERMS)
N_FOLLOWER_TERMS = len(rewards.FOLLOWER_TERMS)

#: (source, field) of each observation column; a compile-time tuple, so that the column
#: loop is unrolled and every branch on the source folds away
_COLUMNS = tuple(zip(*schema.source_table()))
_MEASURED, _RECEIVED, _OWN = (schema.SOURCES.index(s) for s in ("measured", "received", "own"))
_RELATIVE_SPEED = schema.MEASURED.index("relative_speed")
_MEASURED_GAP, _MEASURED_ERROR, _MEASURED_SPEED = (schema.MEASURED.index(q) for q in ("gap", "spacing_error", "speed"))
#: per measured quantity, its index in NOISY_MEASUREMENTS (-1: derived, or measured exactly)
_NOISE_OF = tuple(schema.NOISY_MEASUREMENTS.index(q) if q in schema.NOISY_MEASUREMENTS else -1
                  for q in schema.MEASURED)
_GAP_NOISE, _SPEED_NOISE = (schema.NOISY_MEASUREMENTS.index(q) for q in ("gap", "speed"))
#: the state row of each measured quantity that is a state field (-1: derived)
_MEASURED_ROW = tuple(schema.STATE_FIELD_NAMES.index(q) if q in schema.STATE_FIELD_NAMES else -1
                      for q in schema.MEASURED)
#: Rows per chunk of a step.
CHUNK = 64
#: Switching instants closer than this fraction of dt to a step boundary count as on it.
BOUNDARY_TOLERANCE = 1e-9


# --- the phases of a step, each over the rows lo..hi of a chunk --------------------------------
#
# Each phase loops over its rows itself: a compiled call per row, with a dozen arrays as
# arguments, cost more than the row's arithmetic (measured: the physics ran 2.7x slower).


@inline
def _commands(lo, hi, actions, controlled, base_actions, use_base, trucks, commands, counters):
    """Commanded accelerations of all followers of rows lo..hi into ``commands`` (hi - lo,
    trucks - 1): the baseline's where ``use_base`` (ego mode), overwritten by the agent's
    for the controlled ones."""
    for b in range(lo, hi):
        if not counters[ACTIVE, b]:
            continue
        if use_base:
            for i in range(1, commands.shape[1] + 1):
                commands[b - lo, i - 1] = action_to_command(base_actions[b, i - 1], trucks[U_MIN, b, i],
                                                            trucks[U_MAX, b, i])  # fmt: skip
        for j in range(controlled.shape[1]):
            i = controlled[b, j]
            commands[b - lo, i - 1] = action_to_command(actions[b, j], trucks[U_MIN, b, i], trucks[U_MAX, b, i])


@jit  # not inlined: the rare path stays out of the hot loop
def _leader_split(b, x0, x1, x2, x3, t, dt, trucks, platoon, w_table, w_count, switch_times, nxt, mode):
    """The leader over [t, t + dt] cut at the switching instants inside it: each
    piece with its own w (constant on it) and saturation mode, integrated exactly."""
    end, eps = t + dt, BOUNDARY_TOLERANCE * dt
    start = t
    while True:
        cut = switch_times[b, nxt]
        stop = cut if cut < end - eps else end
        w = disturbance_at(w_table, w_count, b, 0.5 * (start + stop))
        linear, mu, _ = dynamics.leader_input(x3, w, trucks[U_MIN, b, 0], trucks[U_MAX, b, 0], mode)
        generator = dynamics.leader_generator(platoon[K1, b], platoon[K2, b], platoon[K3, b], trucks[TAU, b, 0],
                                              trucks[H, b, 0], 1.0 if linear else 0.0)
        piece = dynamics.expm(generator * (stop - start))
        v_ref = platoon[V_REF, b]
        x0, x1, x2, x3 = (dynamics.leader_component(piece, 0, x0, x1, x2, x3, mu, v_ref),
                          dynamics.leader_component(piece, 1, x0, x1, x2, x3, mu, v_ref),
                          dynamics.leader_component(piece, 2, x0, x1, x2, x3, mu, v_ref),
                          dynamics.leader_component(piece, 3, x0, x1, x2, x3, mu, v_ref))
        if stop == end:
            return x0, x1, x2, x3
        start = stop
        nxt += 1


@inline
def _physics(lo, hi, previous, state, memory, trucks, platoon, counters, leader, w_table, w_count, switch_times,
             commands, dt, mode, in_place):  # fmt: skip
    eps = BOUNDARY_TOLERANCE * dt
    for b in range(lo, hi):
        if not counters[ACTIVE, b]:
            if not in_place:
                state[:, b, :] = previous[:, b, :]
            continue
        t = counters[STEP_COUNT, b] * dt
        end = t + dt
        w = disturbance_at(w_table, w_count, b, t + 0.5 * dt)
        u1 = platoon[LEADER_COMMAND, b]
        x0, x1, x2 = previous[POSITION, b, 0], previous[SPEED, b, 0], previous[ACCELERATION, b, 0]
        linear, mu, applied = dynamics.leader_input(u1, w, trucks[U_MIN, b, 0], trucks[U_MAX, b, 0], mode)
        nxt = counters[SWITCH_NEXT, b]
        if switch_times[b, nxt] < end - eps:
            s1, v1, a1, c1 = _leader_split(b, x0, x1, x2, u1, t, dt, trucks, platoon, w_table, w_count, switch_times,
                                           nxt, mode)  # fmt: skip
        else:
            transition = leader[b, dynamics.LINEAR if linear else dynamics.SATURATED]
            v_ref = platoon[V_REF, b]
            s1 = dynamics.leader_advanced(transition, 0, x0, x1, x2, u1, mu, v_ref)
            v1 = dynamics.leader_advanced(transition, 1, x0, x1, x2, u1, mu, v_ref)
            a1 = dynamics.leader_advanced(transition, 2, x0, x1, x2, u1, mu, v_ref)
            c1 = dynamics.leader_advanced(transition, 3, x0, x1, x2, u1, mu, v_ref)
        while switch_times[b, nxt] <= end + eps:  # instants inside or on the boundary are behind us now
            nxt += 1
        counters[SWITCH_NEXT, b] = nxt
        memory[ACC_BEFORE, b, 0] = x2
        state[POSITION, b, 0], state[SPEED, b, 0], state[ACCELERATION, b, 0] = s1, v1, a1
        state[COMMANDED, b, 0], state[APPLIED, b, 0] = u1, applied
        state[GAP, b, 0], state[ERROR, b, 0] = math.inf, 0.0
        platoon[LEADER_COMMAND, b] = c1
        platoon[DISTURBANCE, b] = w
        counters[STEP_COUNT, b] += 1
        s_ahead = s1
        for i in range(1, state.shape[2]):
            c = commands[b - lo, i - 1]
            u = dynamics.saturate(c, trucks[U_MIN, b, i], trucks[U_MAX, b, i])
            a = previous[ACCELERATION, b, i]
            memory[ACC_BEFORE, b, i] = a
            aa, au, va, vu, sa, su = dynamics.zoh_coefficients(trucks[TAU, b, i], memory[ONE_MINUS_E, b, i], dt)
            s_new, v_new, a_new = dynamics.truck_zoh(previous[POSITION, b, i], previous[SPEED, b, i], a, u, dt,
                                                     sa, su, va, vu, aa, au)  # fmt: skip
            gap = dynamics.gap_to_predecessor(s_ahead, s_new, trucks[LENGTH, b, i])
            state[POSITION, b, i], state[SPEED, b, i], state[ACCELERATION, b, i] = s_new, v_new, a_new
            state[COMMANDED, b, i], state[APPLIED, b, i] = c, u
            state[GAP, b, i] = gap
            state[ERROR, b, i] = dynamics.spacing_error_of(gap, v_new, trucks[R, b, i], trucks[H, b, i])
            s_ahead = s_new


@inline
def _drive_energies(state, b, dt, energies):
    """energies[i] = follower i's drive energy over the step [kJ] (rewards.drive_energy_kj), for
    i = 1 .. trucks - 1 of row b: a loop without indices read from memory, whose branches the
    compiler turns into selects and which it then vectorises (under numpy's error model, see
    platoon_gym._jit.step_jit). One follower at a time, the energy took a fifth of the step."""
    m = state.shape[2]
    for i in range(1, m - 1):
        energies[i] = rewards.drive_energy_kj(state[SPEED, b, i], state[ACCELERATION, b, i], state[GAP, b, i],
                                              state[GAP, b, i + 1], dt)  # fmt: skip
    energies[m - 1] = rewards.drive_energy_kj(state[SPEED, b, m - 1], state[ACCELERATION, b, m - 1],
                                              state[GAP, b, m - 1], math.inf, dt)  # the last has nobody behind


@inline
def _own_costs(state, memory, b, i, dt, energies):
    """Follower i's unweighted costs (rewards.follower_costs), its energy from :func:`_drive_energies`."""
    return rewards.follower_costs(state[ERROR, b, i], state[SPEED, b, i - 1] - state[SPEED, b, i],
                                  state[APPLIED, b, i], state[ACCELERATION, b, i] - memory[ACC_BEFORE, b, i],
                                  energies[i], dt)


@inline
def _rewards(lo, hi, state, memory, platoon, counters, controlled, weights, n_steps, dt, bound, scores, flags,
             agent_terms, write_agent_terms, energies):  # fmt: skip
    n = controlled.shape[1]
    # every follower is controlled (control "all", or ego mode's one follower): controlled[b, j]
    # is j + 1, and a loop over range(1, trucks) lets the compiler drop the checks an index read
    # from memory needs (negative indices wrap around)
    every_follower = n == state.shape[2] - 1
    for b in range(lo, hi):
        if not counters[ACTIVE, b]:
            continue
        collided = False
        for i in range(1, state.shape[2]):
            if state[GAP, b, i] <= 0.0:
                collided = True
        diverged = not (abs(platoon[LEADER_COMMAND, b]) <= bound)  # also true for NaN
        flags[COLLIDED, b], flags[DIVERGED, b] = collided, diverged
        flags[TERMINATED, b], flags[TRUNCATED, b] = collided or diverged, counters[STEP_COUNT, b] >= n_steps[b]
        collision = -1.0 if collided else 0.0
        _drive_energies(state, b, dt, energies)
        sums = rewards.NO_TERMS
        if every_follower:
            for i in range(1, state.shape[2]):
                sums = rewards.less(sums, _own_costs(state, memory, b, i, dt, energies))
        else:
            for j in range(n):
                sums = rewards.less(sums, _own_costs(state, memory, b, controlled[b, j], dt, energies))
        reward = 0.0
        w = b if weights.shape[0] > 1 else 0  # (one row: every platoon's)
        for k in range(N_FOLLOWER_TERMS):  # means over the controlled followers
            scores[k, b] = sums[k] / n
            reward += weights[w, k] * scores[k, b]
        scores[N_FOLLOWER_TERMS, b] = collision
        scores[N_TERMS, b] = reward + weights[w, N_FOLLOWER_TERMS] * collision
        if write_agent_terms:  # each follower's own, unaveraged terms
            for i in range(1, state.shape[2]):
                own = rewards.less(rewards.NO_TERMS, _own_costs(state, memory, b, i, dt, energies))
                for k in range(N_FOLLOWER_TERMS):
                    agent_terms[k, b, i - 1] = own[k]
                agent_terms[N_FOLLOWER_TERMS, b, i - 1] = collision


@inline
def _measured(state, b, i, quantity):
    if quantity == _RELATIVE_SPEED:
        return state[SPEED, b, i - 1] - state[SPEED, b, i]
    return state[_MEASURED_ROW[quantity], b, i]


@inline
def _sensor_error(noise, trucks, b, i, quantity):
    """This instant's error of follower i's reading of a measured quantity (the spacing
    error's follows from the noisy gap and speed, platoon_gym.comm)."""
    if quantity == _MEASURED_ERROR:
        return comm.noise_of(noise, i, _GAP_NOISE) - trucks[H, b, i] * comm.noise_of(noise, i, _SPEED_NOISE)
    if _NOISE_OF[quantity] >= 0:
        return comm.noise_of(noise, i, _NOISE_OF[quantity])
    return 0.0


def _column_expression(source: int, field: int, noisy: bool) -> str:
    """The value of one observation column of follower i of row b, as a Python expression;
    ``noisy``: measured quantities with this instant's sensor error added."""
    if source == _MEASURED:
        if field == _RELATIVE_SPEED:
            value = f"state[{SPEED}, b, i - 1] - state[{SPEED}, b, i]"
        else:
            value = f"state[{_MEASURED_ROW[field]}, b, i]"
        if noisy and (field == _MEASURED_ERROR or _NOISE_OF[field] >= 0):
            value = f"{value} + _sensor_error(noise, trucks, b, i, {field})"
        return value
    if source == _RECEIVED:
        return f"message[{field}]"
    return f"state[{field}, b, i]" if source == _OWN else f"trucks[{field}, b, i]"


def _observe_followers_source() -> str:
    """The source of ``_observe_followers``: for each of its four cases (sensor noise or not,
    ideal V2V or not) a loop over the followers with one assignment per column of
    schema.OBSERVATION_COLUMNS, its source and field written in as literals. (Looping over
    the table, even unrolled, and testing the cases inside the loop cost 3.4x the rest of
    the step: numba kept them as run-time branches and lookups.)"""
    lines = ["def _observe_followers(out, b, controlled, every_follower, state, memory, trucks, platoon, noisy, ideal,",
             "                       dt, noise):",
             '    """Row j of out[b] for follower controlled[b, j] of row b (``every_follower``: j + 1): the columns',
             '    of schema.OBSERVATION_COLUMNS."""',
             "    leader_command = comm.leader_command(platoon, b)"]
    for noisy in (True, False):
        lines.append("    if noisy:" if noisy else "    else:")
        for ideal in (True, False):
            lines.append("        if ideal:" if ideal else "        else:")
            lines.append("            for j in range(out.shape[1]):")
            lines.append("                i = j + 1 if every_follower else controlled[b, j]")
            lines.append("                message = " + ("comm.received_ideal(state, trucks, leader_command, b, i)" if ideal
                                                         else "comm.received_held(memory, trucks, b, i, dt)"))
            lines += [f"                out[b, j, {c}] = {_column_expression(source, field, noisy)}"
                      for c, (source, field) in enumerate(_COLUMNS)]
    return "\n".join(lines) + "\n"


# compiled under this file's name, so that numba caches it (and platoon_gym._jit stamps it) with the rest
exec(compile(_observe_followers_source(), __file__, "exec"))
_observe_followers = inline(_observe_followers)  # noqa: F821


@inline
def observe(rows, state, memory, messages, trucks, platoon, counters, controlled, obs, previous_obs, follower_obs,
            write_follower_obs, dt, first, noise):  # fmt: skip
    """Messages, sensor readings and observation of each row in ``rows`` (``first``: just reset).
    A frozen row (counters[ACTIVE] 0) sees what it saw at its last step: its row of
    ``previous_obs``, and its ``follower_obs`` as they are. ``noise`` (scratch_shapes): this
    instant's sensor errors of one row at a time, drawn by comm.relays and read right after."""
    streams = counters[STREAM]  # a view, made once: views made per row (this and controlled[b]) cost 7 % of the step
    for b in rows:
        if not (first or counters[ACTIVE, b]):
            obs[b] = previous_obs[b]
            continue
        ideal, draws = counters[IDEAL_V2V, b] == 1, counters[DRAWS, b] == 1
        comm.relays(state, memory, messages, trucks, platoon, streams, draws, ideal, b, counters[STEP_COUNT, b], first,
                    noise)  # fmt: skip
        noisy = draws and comm.is_noisy(platoon, b)  # exact sensors add nothing, not + 0.0: -0.0 stays
        _observe_followers(obs, b, controlled, False, state, memory, trucks, platoon, noisy, ideal, dt, noise)
        if write_follower_obs:  # what the baseline followers of ego mode read
            _observe_followers(follower_obs, b, controlled, True, state, memory, trucks, platoon, noisy, ideal, dt,
                               noise)  # fmt: skip


# --- entry points ------------------------------------------------------------------------------


def _chunk(lo, hi, actions, base_actions, previous, state, in_place, obs, previous_obs, use_base, memory,
           messages, trucks, platoon, counters, leader, w_table, w_count, switch_times, controlled, weights,
           n_steps, scores, flags, agent_terms, follower_obs, scalars, scratch):  # fmt: skip
    """Every phase of the step for the rows lo..hi, which stay in cache meanwhile. The
    baseline followers of ego mode (``use_base``) read ``follower_obs``; ``agent_terms``
    is written where it holds every row, (N_TERMS, batch, trucks - 1). ``scalars`` is
    (dt, mode, bound) as one argument: CPython passes a call of more than 30 arguments
    as *args, which numba cannot inline; ``scratch`` is (commands, noise, energies) of
    :func:`scratch_shapes` (commands: the followers', which the physics reads)."""
    dt, mode, bound = scalars
    commands, noise, energies = scratch
    write_agent_terms = agent_terms.shape[0] == N_TERMS and agent_terms.shape[1] == state.shape[1]
    _commands(lo, hi, actions, controlled, base_actions, use_base, trucks, commands, counters)
    _physics(lo, hi, previous, state, memory, trucks, platoon, counters, leader, w_table, w_count, switch_times,
             commands, dt, mode, in_place)  # fmt: skip
    _rewards(lo, hi, state, memory, platoon, counters, controlled, weights, n_steps, dt, bound, scores, flags,
             agent_terms, write_agent_terms, energies)  # fmt: skip
    observe(range(lo, hi), state, memory, messages, trucks, platoon, counters, controlled, obs, previous_obs,
            follower_obs, use_base, dt, False, noise)  # fmt: skip


# One chunk's code, compiled twice: inlined into the one-thread step (a compiled call with
# thirty array arguments costs about 2 us, as much as a small batch's whole step), and as a
# call of its own from the threaded step (whose parallel loop must be a single block).
_chunk_inlined = inline(_chunk)
_chunk_called = step_jit(_chunk)


@inline
def _finite(actions):
    for b in range(actions.shape[0]):
        for j in range(actions.shape[1]):
            if not math.isfinite(actions[b, j]):
                return False
    return True


@step_jit
def step(actions, base_actions, previous, state, in_place, obs, previous_obs, use_base, block_addresses, block_shapes,
         dt, mode, bound):  # fmt: skip
    """One control period of every active row (see the module docstring); inactive
    rows keep their state, and their row of ``previous_obs`` (the last step's observation)
    is copied. Writes ``obs`` (float32) for every row and, if asked, ``follower_obs``.
    ``in_place``: ``previous`` is ``state``. The batch's blocks, which change only when its
    layout does, come as a :func:`platoon_gym.block_table.block_table` (block_table.BLOCKS
    names them). Returns False, changing nothing, if an action is not finite."""
    if not _finite(actions):
        return False
    (memory, messages, trucks, platoon, counters, leader, w_table, w_count, switch_times, controlled, weights, n_steps,
     scores, flags, agent_terms, follower_obs, commands, noise, energies) = block_table.unpack(
        block_addresses, block_shapes)  # fmt: skip
    n_rows = state.shape[1]
    for lo in range(0, n_rows, CHUNK):
        _chunk_inlined(lo, min(lo + CHUNK, n_rows), actions, base_actions, previous, state, in_place, obs,
                       previous_obs, use_base, memory, messages, trucks, platoon, counters, leader, w_table, w_count,
                       switch_times, controlled, weights, n_steps, scores, flags, agent_terms, follower_obs,
                       (dt, mode, bound), (commands, noise, energies))  # fmt: skip
    return True


@parallel_jit(error_model="numpy")
def step_parallel(actions, base_actions, previous, state, in_place, obs, previous_obs, use_base, block_addresses,
                  block_shapes, dt, mode, bound):  # fmt: skip
    """:func:`step` with the chunks shared among numba's threads (NUMBA_NUM_THREADS): rows
    are independent, so it gives the same bits; it pays off from PARALLEL_ROWS rows on."""
    if not _finite(actions):
        return False
    (memory, messages, trucks, platoon, counters, leader, w_table, w_count, switch_times, controlled, weights, n_steps,
     scores, flags, agent_terms, follower_obs, commands, noise, energies) = block_table.unpack(
        block_addresses, block_shapes)  # fmt: skip
    n_rows = state.shape[1]
    for chunk in prange((n_rows + CHUNK - 1) // CHUNK):
        # each chunk's own scratch, shaped as the table's (which one thread uses)
        scratch = (np.empty_like(commands), np.empty_like(noise), np.empty_like(energies))
        _chunk_called(chunk * CHUNK, min(chunk * CHUNK + CHUNK, n_rows), actions, base_actions, previous, state,
                      in_place, obs, previous_obs, use_base, memory, messages, trucks, platoon, counters,
                      leader, w_table, w_count, switch_times, controlled, weights, n_steps, scores, flags,
                      agent_terms, follower_obs, (dt, mode, bound), scratch)  # fmt: skip
    return True


def scratch_shapes(n_trucks: int) -> tuple[tuple[int, ...], ...]:
    """Shapes of the step's scratch arrays (block_table.BLOCKS' last three): a chunk's follower
    commands, one row's sensor errors, one row's drive energies."""
    return (CHUNK, n_trucks - 1), (len(comm.NOISE_STD), n_trucks), (n_trucks,)


#: Rows from which :func:`step_parallel` is faster than :func:`step` (threads cost ~20 us to start).
PARALLEL_ROWS = 512
