"""The compiled reset of a batch's rows: the start of an episode at equilibrium, its
first observation, and, where nothing at a reset draws outside compiled code, both
together with the draws in one call.

A reset draws from each row's generator, in this order (``PlatoonTask.reset_rows``):
the parameters (:func:`platoon_gym.params.realise_rows`), the scenario, the ego, the
initial spacing errors, and the seed of the row's stream (where its steps draw). The
parameters, the ego and the seed are drawn in compiled code (:mod:`platoon_gym.draws`).
A scenario that draws and initial spacing errors are numpy's own draws in Python, between
the parameters' and the seed's, so such a reset takes three compiled calls (draw the
parameters, :func:`start_rows`, :func:`first_observation`) and Python's bookkeeping
around them. Where neither draws (every registered id), :func:`reset_rows` does it all
at once, drawing the same numbers in the same order: the single env's randomised reset
spent 36 us in ``PlatoonTask.reset_rows`` the first way, 15 us the second.
"""

from __future__ import annotations

import math

import numpy as np
from numba import prange

from platoon_gym import comm, dynamics
from platoon_gym._jit import jit, parallel_jit
from platoon_gym.draws import int64_seeds, integer_below
from platoon_gym.kernel import (ACC_BEFORE, ACTIVE, DISTURBANCE, DRAWS, ERROR, GAP, H, IDEAL_V2V, K1, K2, K3,
                                LEADER_COMMAND, LEADER_READY, LENGTH, ONE_MINUS_E, POSITION, R, SPEED, STEP_COUNT,
                                STREAM, SWITCH_NEXT, TAU, V_REF, observe)
from platoon_gym.params import draw_rows


def _start_rows(rows, values, gains, permutation_rows, v_ref, errors, loss_model, noise_std, streams, state, memory,
                messages, trucks, platoon, counters, leader, permutation, has_params, first_switch, dt,
                link_parameters):  # fmt: skip
    """Put ``rows`` at equilibrium at V0: per-truck parameters ``values`` (len(TRUCK_PARAMETERS),
    len(rows), m) and the memory rows derived from them, the leader's
    ``gains`` (len(rows), 3) and its exact transition (kept where the row's leader is the one it
    had), every truck at v_ref at its desired gap plus ``errors`` [m], zero acceleration, input
    and controller state, step 0, and communication at equilibrium (comm.start_row) with the
    rows' loss model and sensor noise stds. Each row's order of trucks ``permutation_rows``
    (len(rows), m) and its stream's seed ``streams`` (len(rows); empty: the rows draw nothing
    while stepping) are kept, and its switching pointer starts at ``first_switch[row]`` (the
    batch's, of the row's disturbance table: PlatoonBatch.begin_reset). ``trucks`` holds the
    leading values (schema.truck_parameter_rows); the others must equal ``link_parameters``
    (what the batch holds once for every row). Raises ValueError if a row needs memory rows
    the block lacks, or has other links' parameters."""
    misfit = np.zeros(rows.size, dtype=np.bool_)
    other_links = np.zeros(rows.size, dtype=np.bool_)
    held = trucks.shape[0]
    seeded = streams.size > 0
    for k in prange(rows.size):
        b = rows[k]
        k1, k2, k3 = gains[k, 0], gains[k, 1], gains[k, 2]
        tau, h = values[TAU, k, 0], values[H, k, 0]
        same_leader = (counters[LEADER_READY, b] == 1 and platoon[K1, b] == k1 and platoon[K2, b] == k2
                       and platoon[K3, b] == k3 and trucks[TAU, b, 0] == tau and trucks[H, b, 0] == h)  # fmt: skip
        if not same_leader:
            dynamics.leader_transition_into(leader[b], k1, k2, k3, tau, h, dt)
            counters[LEADER_READY, b] = 1
        for p in range(held):
            for i in range(state.shape[2]):
                trucks[p, b, i] = values[p, k, i]
        for p in range(held, values.shape[0]):
            for i in range(state.shape[2]):
                if values[p, k, i] != link_parameters[p - held, i]:
                    other_links[k] = True
        for i in range(state.shape[2]):
            memory[ONE_MINUS_E, b, i] = dynamics.one_minus_decay(trucks[TAU, b, i], dt)
            for f in range(state.shape[0]):
                state[f, b, i] = 0.0
            state[SPEED, b, i] = v_ref[k]
            memory[ACC_BEFORE, b, i] = 0.0
            permutation[b, i] = permutation_rows[k, i]
        state[GAP, b, 0] = math.inf
        for i in range(1, state.shape[2]):
            r, h_i, length = trucks[R, b, i], trucks[H, b, i], trucks[LENGTH, b, i]
            state[POSITION, b, i] = state[POSITION, b, i - 1] - (r + h_i * v_ref[k] + errors[k, i] + length)
            gap = dynamics.gap_to_predecessor(state[POSITION, b, i - 1], state[POSITION, b, i], length)
            state[GAP, b, i] = gap
            state[ERROR, b, i] = dynamics.spacing_error_of(gap, v_ref[k], r, h_i)
        platoon[LEADER_COMMAND, b] = 0.0
        platoon[V_REF, b] = v_ref[k]
        platoon[DISTURBANCE, b] = 0.0
        platoon[K1, b], platoon[K2, b], platoon[K3, b] = k1, k2, k3
        fit = comm.start_row(messages, memory, values[:, k], platoon, b, dt, loss_model, noise_std)
        counters[IDEAL_V2V, b] = 1 if fit != 0 else 0
        misfit[k] = fit < 0
        counters[STEP_COUNT, b] = 0
        counters[SWITCH_NEXT, b] = first_switch[b]
        counters[ACTIVE, b] = 1
        counters[DRAWS, b] = 1 if seeded else 0
        if seeded:
            counters[STREAM, b] = streams[k]
        has_params[b] = True
    if misfit.any():
        raise ValueError("a row has links that delay or lose messages, but its batch was built without their "
                         "memory rows: build it with PlatoonBatch(..., links=True)")
    if other_links.any():
        raise ValueError("a row's links have other parameters than the link_parameters its batch holds for every "
                         "row: build the batch with link_parameters=None")


#: On one thread, and on numba's threads: each new leader costs two 6x6 matrix exponentials
#: (under 2 us for both), and a row reset right after a step, whose blocks are out of cache, ~3 us in all.
#: Two threads matched one at 8 such rows and took 0.57 of its time at 64.
start_rows = jit(_start_rows)
start_rows_parallel = parallel_jit(_start_rows)
PARALLEL_RESETS = 12


def threaded(n_rows: int) -> bool:
    """Whether a reset of ``n_rows`` rows runs its start and first observation on numba's threads."""
    return n_rows >= PARALLEL_RESETS


def _first_observation(rows, state, memory, messages, trucks, platoon, counters, controlled, obs, follower_obs,
                       write_follower_obs, dt, flags, scores):  # fmt: skip
    """The end flags and scores of the listed rows cleared, then their messages, sensor
    readings and observation (after their start, and after their streams are seeded)."""
    for k in prange(rows.size):
        b = rows[k]
        for f in range(flags.shape[0]):
            flags[f, b] = False
        for f in range(scores.shape[0]):
            scores[f, b] = 0.0
        # (first: the row relays and observes anew, it copies no previous observation)
        observe(rows[k:k + 1], state, memory, messages, trucks, platoon, counters, controlled, obs, obs, follower_obs,
                write_follower_obs, dt, True, np.empty((len(comm.NOISE_STD), state.shape[2])))  # fmt: skip


first_observation = jit(_first_observation)
first_observation_parallel = parallel_jit(_first_observation)


#: reset_rows' ``ego``: every follower is controlled, or the ego is drawn
NO_EGO, RANDOM_EGO = 0, -1


@jit
def reset_rows(rows, handles, plan, ego, v_ref, loss_model, noise_std, seed_streams, controlled, obs, follower_obs,
               write_follower_obs, flags, scores, threaded, state, memory, messages, trucks, platoon, counters,
               leader, permutation, has_params, first_switch, dt, link_parameters):  # fmt: skip
    """The reset of ``rows`` of one config where only compiled code draws: per row, its
    parameters from the generator behind ``handles[k]`` (``plan``: the config's
    ``PlatoonConfig._draw_plan``, as :func:`platoon_gym.params.realise_rows` draws them),
    its ego (``ego``: the truck index of a fixed one, RANDOM_EGO to draw it as
    ``integers(1, n_trucks)``, NO_EGO where every follower is controlled), then its
    stream's seed if ``seed_streams``; then :func:`start_rows` at ``v_ref`` with
    no spacing errors and :func:`first_observation`, both on numba's threads if ``threaded``
    (the draws stay on one: each row's in turn). The arguments from ``state`` on are
    PlatoonBatch.begin_reset's. Returns the first k whose leader gains have k3 > 1 (see
    PlatoonTask's warning), or -1."""
    n, m = rows.size, plan[0].shape[2]
    values, order, gains = draw_rows(handles, plan[0], plan[1], plan[2], plan[3], plan[4], plan[5], plan[6], plan[7],
                                     plan[8], plan[9])  # fmt: skip
    if ego != NO_EGO:
        for k in range(n):
            controlled[rows[k], 0] = integer_below(handles[k], 1, m) if ego == RANDOM_EGO else ego
    streams = np.empty(n if seed_streams else 0, dtype=np.int64)
    int64_seeds(handles, streams)
    start = (values, gains, order, np.full(n, v_ref), np.zeros((n, m)), loss_model, noise_std, streams, state, memory,
             messages, trucks, platoon, counters, leader, permutation, has_params, first_switch, dt, link_parameters)
    if threaded:
        start_rows_parallel(rows, *start)
        first_observation_parallel(rows, state, memory, messages, trucks, platoon, counters, controlled, obs,
                                   follower_obs, write_follower_obs, dt, flags, scores)  # fmt: skip
    else:
        start_rows(rows, *start)
        first_observation(rows, state, memory, messages, trucks, platoon, counters, controlled, obs, follower_obs,
                          write_follower_obs, dt, flags, scores)  # fmt: skip
    for k in range(n):
        if gains[k, 2] > 1.0:
            return k
    return -1
