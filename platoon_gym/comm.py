"""V2V communication and sensing: what each follower receives from its
predecessor and what its sensors measure. The only place in platoon_gym that
decides it; the compiled step (:mod:`platoon_gym.kernel`) calls
:func:`relays` and :func:`received_ideal` / :func:`received_held`, and the observation's
"received" columns (:data:`platoon_gym.schema.RECEIVED`) hold the answer.

Broadcast. At every control instant t_k each truck broadcasts its message
(a_i(t_k), c_i(t_k)): its acceleration, and its latest command (with its
driveline lag tau_i and braking limit u_min,i, which do not change within an
episode). A follower's latest command is the one it applied over
[t_{k-1}, t_k): it chooses the next one at t_k, at the same instant as its own
follower, so that one cannot have it yet. The leader's is its controller
output u_1(t_k): its controller runs in continuous time, so its current value
is known at t_k. Messages go out at the control rate (10 Hz at the default
dt, the usual beacon rate).

Delay (``v2v_delay`` D_i [s], per receiving truck). A message sent at t_k
arrives at t_k + D_i. A follower's controller acts at control instants only
(its command is held over each period), so a message that arrives between two
instants is used from the next one: at t_j the follower holds the newest
message sent at or before t_j - D_i, i.e. from d_i = ceil(D_i / dt) periods
ago (:func:`delay_steps`), and the observation's ``message_age`` is its true
age t_j - t_k >= D_i. D = 0 is the thesis's ideal V2V (age 0).

Loss (``v2v_loss`` p_i, ``v2v_burst_length`` B_i, ``v2v_loss_model``). Each
link is a two-state Markov chain over its messages (Gilbert-Elliott): in the
bad state every message is lost, in the good state none. "bernoulli" loses
each message independently with probability p (the chain with P(good->bad) =
p, P(bad->good) = 1 - p); "gilbert_elliott" has long-run loss p and mean burst
B messages: P(bad->good) = 1/B, P(good->bad) = p / (B (1 - p))
(:func:`burst_transitions`). A follower that loses a message keeps the last
one it received, whose age keeps growing. An episode starts with every link
in its stationary state and every follower holding the platoon's equilibrium
message (as if it had been cruising with messages flowing).

Sensor noise (``sensor_noise``: a std per quantity of
:data:`platoon_gym.schema.NOISY_MEASUREMENTS`). Every control instant each
follower's measured gap, relative speed, own speed and own acceleration get
independent zero-mean Gaussian errors; the spacing error it observes is
computed from the noisy gap and speed, e + n_gap - h n_speed. Rewards, metrics
and ``info`` use the true values.

Randomness. Lost messages and noise come from a per-episode stream seeded at
reset from the env's generator (one 64-bit draw, after every other draw of the
reset, only when the config can lose messages or add noise), so ideal
communication draws nothing and leaves every trajectory as it was. The stream
is splitmix64 (:func:`uniform`), its normals from a ziggurat
(:func:`standard_normal`), all inlined in the compiled step. Both take a stream's
state and return it advanced: a row's state is ``counters[STREAM]`` (int64 bits),
which a loop over the row's trucks reads once and stores once.
"""

from __future__ import annotations

import math

import numpy as np

from platoon_gym import schema
from platoon_gym._jit import inline

_ACC = schema.STATE_FIELD_NAMES.index("acceleration")
_COMMAND = schema.STATE_FIELD_NAMES.index("u_commanded")
_LEADER_COMMAND = schema.PLATOON_FIELDS.index("leader_command")
_LOSS_MODEL = schema.PLATOON_FIELDS.index("loss_model")
NOISE_STD = _NOISE_STD = tuple(schema.PLATOON_FIELDS.index(f"noise_{q}") for q in schema.NOISY_MEASUREMENTS)
_TAU, _U_MIN, _DELAY, _LOSS, _BURST = (schema.TRUCK_PARAMETER_NAMES.index(name)
                                       for name in ("tau", "u_min", "v2v_delay", "v2v_loss", "v2v_burst_length"))
_SENT_ACC, _SENT_COMMAND = (schema.SENT.index(name) for name in ("acceleration", "command"))
_HELD_ACC, _HELD_COMMAND, _HELD_AGE, _LINK_BAD, _DELIVERED = (
    schema.MEMORY_ROWS.index(name) for name in ("held_acceleration", "held_command", "held_age", "link_bad",
                                                "delivered"))
#: Rows of ``memory`` derived from the parameters at reset.
_DELAY_STEPS, _GOOD_TO_BAD, _BAD_TO_GOOD = (schema.MEMORY_ROWS.index(name)
                                            for name in ("delay_steps", "p_good_to_bad", "p_bad_to_good"))
#: A memory block of these many rows holds the links' rows.
_WITH_LINKS = schema.memory_rows(True)
_GILBERT_ELLIOTT = schema.LOSS_MODELS.index("gilbert_elliott")
#: A delay within this fraction of a period of a whole number of periods counts as that number.
DELAY_TOLERANCE = 1e-9
_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_MIX1, _MIX2 = np.uint64(0xBF58476D1CE4E5B9), np.uint64(0x94D049BB133111EB)
_S30, _S27, _S31, _S11 = np.uint64(30), np.uint64(27), np.uint64(31), np.uint64(11)


@inline
def delay_steps(delay, dt):
    """d = ceil(D / dt): the periods a message waits before a follower can use it."""
    return max(int(math.ceil(delay / dt - DELAY_TOLERANCE)), 0)


def burst_transitions(rate: float, burst: float) -> tuple[float, float]:
    """(P(good -> bad), P(bad -> good)) of a Gilbert-Elliott link with long-run loss
    ``rate`` and mean burst ``burst`` [messages]. The link must recover between bursts,
    so a rate above B / (B + 1) cannot be reached: a ValueError says so."""
    if rate <= 0.0:
        return 0.0, 1.0
    if rate >= 1.0:
        return 1.0, 0.0
    recover = 1.0 / burst
    fail = rate * recover / (1.0 - rate)
    if fail > 1.0 + 1e-12:
        raise ValueError(f"a loss rate of {rate:g} needs v2v_burst_length >= rate / (1 - rate) = "
                         f"{rate / (1.0 - rate):.6g} messages (the link must recover between bursts), got {burst:g}")
    return min(fail, 1.0), recover


@inline
def link_transitions(rate, burst, model):
    """:func:`burst_transitions`, or for model "bernoulli" (independent losses) (p, 1 - p)."""
    if rate <= 0.0:
        return 0.0, 1.0
    if rate >= 1.0:
        return 1.0, 0.0
    if model != _GILBERT_ELLIOTT:
        return rate, 1.0 - rate
    recover = 1.0 / burst
    return min(rate * recover / (1.0 - rate), 1.0), recover


# --- the stream ---------------------------------------------------------------------------------


@inline
def _splitmix(state):
    """(the next 64-bit word, the advanced state) of a splitmix64 stream, both uint64."""
    state = state + _GOLDEN
    z = (state ^ (state >> _S30)) * _MIX1
    z = (z ^ (z >> _S27)) * _MIX2
    return z ^ (z >> _S31), state


@inline
def uniform(state):
    """(a float64 in [0, 1): the top 53 bits of the next word, the advanced state)."""
    word, state = _splitmix(state)
    return np.float64(word >> _S11) * (1.0 / 9007199254740992.0), state


# Standard normals: the ziggurat of Marsaglia and Tsang (2000), 256 layers of equal area V over
# f(x) = exp(-x^2 / 2), x >= 0. With x_0 = R and f(x_i) = f(x_{i-1}) + V / x_{i-1} (i = 1 .. 254):
# layer 0 is the rectangle [0, R] x [0, f(R)] plus the tail beyond R (as wide as V / f(R)), layer
# i = 1 .. 255 the rectangle [0, x_{i-1}] x [f(x_{i-1}), f(x_i)], with x_255 = 0 (f = 1). A word
# picks a layer (8 bits), a sign (1 bit) and a point x of the layer's width (52 bits); x < x_i is
# under the curve (99 % of draws). Else a layer i >= 1 draws the point's height and keeps it if it
# is under f(x) (a new word otherwise), and layer 0 draws from the tail (Marsaglia 1964). Box-Muller
# (a log, a root, a sine and a cosine per two) made sensor noise cost more than the whole step.
_ZIGGURAT_R = 3.6541528853610088  # x_0, where the tail starts
_ZIGGURAT_V = 4.92867323399e-3  # each layer's area


def _ziggurat_tables() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(width / 2^52, inner edge x_i, f at the layer's bottom, f at its top) of the 256 layers."""
    f = lambda x: math.exp(-0.5 * x * x)  # noqa: E731
    edges = [_ZIGGURAT_R]
    for _ in range(254):
        edges.append(math.sqrt(-2.0 * math.log(_ZIGGURAT_V / edges[-1] + f(edges[-1]))))
    edges.append(0.0)
    widths = [_ZIGGURAT_V / f(_ZIGGURAT_R)] + edges[:-1]
    bottoms = [0.0] + [f(x) for x in edges[:-1]]
    tops = [f(x) for x in edges]
    return (np.array(widths) / 2.0**52, np.array(edges), np.array(bottoms), np.array(tops))


ZIGGURAT_SCALE, ZIGGURAT_INNER, ZIGGURAT_BOTTOM, ZIGGURAT_TOP = _ziggurat_tables()
_LAYER_MASK, _SIGN_SHIFT, _POSITION_SHIFT = np.uint64(0xFF), np.uint64(8), np.uint64(12)
_SIGNS = np.array([1.0, -1.0])  # by the word's sign bit


@inline
def standard_normal(state):
    """(a standard normal, the advanced state) of a stream's state (uint64; see the comment
    above). Taking the state, not ``streams[b]``, lets several draws in a row keep it in a
    register: through ``streams``, each draw stored and reloaded it, which the compiler
    cannot skip (the step's other writes might alias it)."""
    while True:
        word, state = _splitmix(state)
        layer = int(word & _LAYER_MASK)
        # a factor, not a branch on the bit, which the processor mispredicted every other draw
        # (8.3 -> 4.3 ns a normal); times -1.0 is negation exactly, so the numbers are the same
        sign = _SIGNS[int((word >> _SIGN_SHIFT) & np.uint64(1))]
        x = np.float64(word >> _POSITION_SHIFT) * ZIGGURAT_SCALE[layer]
        if x < ZIGGURAT_INNER[layer]:
            return sign * x, state
        if layer == 0:
            while True:  # 1 - u is in (0, 1]: the logs are finite
                u, state = uniform(state)
                dx = -math.log(1.0 - u) / _ZIGGURAT_R
                u, state = uniform(state)
                dy = -math.log(1.0 - u)
                if dy + dy > dx * dx:
                    return sign * (_ZIGGURAT_R + dx), state
        low = ZIGGURAT_BOTTOM[layer]
        u, state = uniform(state)
        if low + u * (ZIGGURAT_TOP[layer] - low) < math.exp(-0.5 * x * x):
            return sign * x, state


# --- reset, broadcast, delivery -----------------------------------------------------------------


@inline
def start_row(messages, memory, parameters, platoon, b, dt, loss_model, noise_std):
    """Row b at equilibrium, its realised ``parameters`` (TRUCK_PARAMETERS, trucks) given:
    the derived link rows, every slot of the message history
    holding the equilibrium message, each follower holding it as sent d_i periods ago.
    Returns 1 where the row's V2V is ideal (no follower's link delays or loses), which
    lets the step skip the history (:func:`relays`), 0 where it is not, and -1 where the
    row needs rows the memory block lacks (schema.memory_rows: a link that delays or
    loses): the row is then set up as ideal, so that nothing reads or writes the missing
    rows, and the caller raises."""
    has_links = memory.shape[0] >= _WITH_LINKS
    platoon[_LOSS_MODEL, b] = loss_model
    for q in range(len(_NOISE_STD)):
        platoon[_NOISE_STD[q], b] = noise_std[q]
    ideal = True
    for i in range(parameters.shape[1]):
        d = delay_steps(parameters[_DELAY, i], dt)
        if i >= 1 and (d > 0 or parameters[_LOSS, i] > 0.0):
            ideal = False
        if has_links:
            fail, recover = link_transitions(parameters[_LOSS, i], parameters[_BURST, i], loss_model)
            memory[_DELAY_STEPS, b, i], memory[_GOOD_TO_BAD, b, i], memory[_BAD_TO_GOOD, b, i] = d, fail, recover
            for slot in range(messages.shape[0]):
                messages[slot, _SENT_ACC, b, i] = 0.0
                messages[slot, _SENT_COMMAND, b, i] = 0.0
            memory[_HELD_ACC, b, i], memory[_HELD_COMMAND, b, i] = 0.0, 0.0
            memory[_HELD_AGE, b, i] = d if i >= 1 else 0.0  # the leader receives nothing: delivered, age 0, always
            memory[_LINK_BAD, b, i], memory[_DELIVERED, b, i] = 0.0, 1.0
    if not ideal and not has_links:
        return -1
    return 1 if ideal else 0


@inline
def relays(state, memory, messages, trucks, platoon, streams, draws, ideal, b, k, first, noise):
    """This instant's V2V and sensing of row b (step k): :func:`broadcast` and :func:`deliver`,
    or where the row's V2V is ideal only the sensors' draws (into ``noise``, (NOISY_MEASUREMENTS,
    trucks), which :func:`noise_of` reads): each follower then holds its
    predecessor's message of this instant, which :func:`received_ideal` reads from the state, so the
    history and the held rows are neither written nor read (about a fifth of the rows the
    step touches per truck)."""
    if ideal:
        if draws and is_noisy(platoon, b):
            stream = np.uint64(streams[b])  # kept in a register over the row's trucks
            for i in range(1, memory.shape[2]):
                stream = _draw_noise(noise, platoon, stream, b, i)
            streams[b] = np.int64(stream)
    else:
        broadcast(state, platoon, messages, b, k)
        deliver(messages, memory, trucks, platoon, streams, draws, b, k, first, noise)


@inline
def broadcast(state, platoon, messages, b, k):
    """Every truck of platoon b sends its message of step k into the history slot k mod depth."""
    slot = k % messages.shape[0]
    messages[slot, _SENT_ACC, b, 0] = state[_ACC, b, 0]
    messages[slot, _SENT_COMMAND, b, 0] = platoon[_LEADER_COMMAND, b]
    for i in range(1, state.shape[2]):
        messages[slot, _SENT_ACC, b, i] = state[_ACC, b, i]
        messages[slot, _SENT_COMMAND, b, i] = state[_COMMAND, b, i]


@inline
def deliver(messages, memory, trucks, platoon, streams, draws, b, k, first, noise):
    """At step k, each follower of row b takes the message sent d_i steps ago unless
    its link loses it, and its sensors draw this instant's noise. ``first``: the
    reset's instant, where the link takes its stationary state and nothing is lost."""
    depth = messages.shape[0]
    now = k % depth  # once per row, not per truck
    noisy = draws and is_noisy(platoon, b)
    stream = np.uint64(streams[b])  # the row's stream state, kept in a register over its trucks
    for i in range(1, memory.shape[2]):
        lost = False
        if draws and trucks[_LOSS, b, i] > 0.0:
            fail, recover = memory[_GOOD_TO_BAD, b, i], memory[_BAD_TO_GOOD, b, i]
            u, stream = uniform(stream)
            if first:  # stationary: bad with probability fail / (fail + recover) = the loss rate
                bad = u < fail / (fail + recover)
            elif memory[_LINK_BAD, b, i] > 0.0:
                bad = not (u < recover)
            else:
                bad = u < fail
            memory[_LINK_BAD, b, i] = 1.0 if bad else 0.0
            lost = bad and not first
        memory[_DELIVERED, b, i] = 0.0 if lost else 1.0
        if not lost:
            d = int(memory[_DELAY_STEPS, b, i])  # <= depth - 1: the history is as deep as the longest delay needs
            slot = now - d if now >= d else now - d + depth
            memory[_HELD_ACC, b, i] = messages[slot, _SENT_ACC, b, i - 1]
            memory[_HELD_COMMAND, b, i] = messages[slot, _SENT_COMMAND, b, i - 1]
            memory[_HELD_AGE, b, i] = d
        else:
            memory[_HELD_AGE, b, i] += 1.0
        if noisy:
            stream = _draw_noise(noise, platoon, stream, b, i)
    streams[b] = np.int64(stream)


@inline
def _draw_noise(noise, platoon, stream, b, i):
    """This instant's sensor errors of follower i of row b into ``noise[:, i]``, drawn from the
    row's stream state ``stream`` (uint64); returns the advanced state."""
    for q in range(len(_NOISE_STD)):
        value, stream = standard_normal(stream)
        noise[q, i] = platoon[_NOISE_STD[q], b] * value
    return stream


@inline
def received_ideal(state, trucks, leader_command, b, i):
    """What follower i >= 1 of platoon b holds from truck i - 1 now over ideal V2V, in the
    order of schema.RECEIVED: the message :func:`broadcast` sends this instant (the
    acceleration and command; ``leader_command`` is the leader's), the sender's lag and
    braking limit, and the message's age (0 s)."""
    command = state[_COMMAND, b, i - 1] if i > 1 else leader_command
    return state[_ACC, b, i - 1], command, trucks[_TAU, b, i - 1], trucks[_U_MIN, b, i - 1], 0.0


@inline
def received_held(memory, trucks, b, i, dt):
    """:func:`received_ideal` for a row whose links delay or lose: the message follower i
    holds (:func:`deliver`) and its age [s]."""
    return (memory[_HELD_ACC, b, i], memory[_HELD_COMMAND, b, i], trucks[_TAU, b, i - 1],
            trucks[_U_MIN, b, i - 1], memory[_HELD_AGE, b, i] * dt)


@inline
def leader_command(platoon, b):
    """The command the leader of row b broadcasts now (its controller output)."""
    return platoon[_LEADER_COMMAND, b]


@inline
def noise_of(noise, i, q):
    """This instant's sensor error of follower i's quantity q (index in NOISY_MEASUREMENTS), of
    the row whose :func:`relays` drew ``noise``."""
    return noise[q, i]


@inline
def is_noisy(platoon, b):
    for q in range(len(_NOISE_STD)):
        if platoon[_NOISE_STD[q], b] > 0.0:
            return True
    return False
