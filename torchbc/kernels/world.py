"""Maze rejection sampling (design §1.7) and the World's sensor and transition tables (§3.1)."""

from __future__ import annotations

import numpy as np

from torchbc.kernels.base import _jit

# ---------------------------------------------------------------- maze rejection sampling

_U64 = np.uint64
_GAMMA64, _M1_64, _M2_64 = _U64(0x9E3779B97F4A7C15), _U64(0xBF58476D1CE4E5B9), _U64(0x94D049BB133111EB)


def _sm_next_py(st):
    """rng.SplitMix64.next_u64 on the state st[0] (uint64, wrapping)."""
    z = st[0] + _GAMMA64
    st[0] = z
    z = (z ^ (z >> _U64(30))) * _M1_64
    z = (z ^ (z >> _U64(27))) * _M2_64
    return z ^ (z >> _U64(31))


_sm_next = _jit(_sm_next_py)


def _sm_below_py(st, n):
    """rng.SplitMix64.below(n): uniform in [0, n) by rejection (no modulo bias)."""
    un = _U64(n)
    rem = (_U64(0) - un) % un  # 2**64 mod n
    while True:
        r = _sm_next(st)
        if rem == _U64(0) or r < _U64(0) - rem:
            return np.int64(r % un)


_sm_below = _jit(_sm_below_py)


def _maze_complexity_py(key, n, n_walls, forest):
    """generate._draw's complexity (the start-goal path length, -1 if none) for the draw keyed by `key`,
    drawing the same numbers in the same order: recursive division (generate._split, its recursion as a
    stack), the goal, the room tree's path length (generate._tree_path_length). generate_maze uses it to
    reject draws quickly and checks the accepted draw's complexity against the Python one."""
    st = np.empty(1, np.uint64)
    st[0] = _U64(key)
    cap = 2 * n_walls + 1
    x0 = np.zeros(cap, np.int64)
    y0 = np.zeros(cap, np.int64)
    x1 = np.zeros(cap, np.int64)
    y1 = np.zeros(cap, np.int64)
    kid = np.full((cap, 2), -1, np.int64)
    x1[0], y1[0] = n - 1, n - 1
    n_nodes = 1
    door = np.zeros((n + 2, n + 2), np.bool_)  # door[y + 1, x + 1]
    w_h = np.zeros(n_walls, np.bool_)
    w_p = np.zeros(n_walls, np.int64)
    w_lo = np.zeros(n_walls, np.int64)
    w_hi = np.zeros(n_walls, np.int64)
    w_dx = np.zeros(n_walls, np.int64)
    w_dy = np.zeros(n_walls, np.int64)
    n_w = 0
    stack = np.empty(cap, np.int64)
    pend = np.empty(cap, np.int64)  # -1 not visited, -2 both children tried, else the child still to try
    pos = np.empty(n + 1, np.int64)
    for _ in range(n_walls):
        stack[0], pend[0] = 0, -1
        sp = 1
        done = False
        while sp > 0 and not done:
            c = stack[sp - 1]
            if pend[sp - 1] == -1 and kid[c, 0] == -1:  # a leaf: split it (generate._split)
                first_h = (_sm_next(st) >> _U64(63)) != _U64(0)
                for t in range(2):
                    horizontal = first_h if t == 0 else not first_h
                    k = 0
                    if horizontal:
                        for r in range(y0[c] + 1, y1[c]):
                            if not door[r + 1, x0[c]] and not door[r + 1, x1[c] + 2]:
                                pos[k] = r
                                k += 1
                    else:
                        for q in range(x0[c] + 1, x1[c]):
                            if not door[y0[c], q + 1] and not door[y1[c] + 2, q + 1]:
                                pos[k] = q
                                k += 1
                    if k == 0:
                        continue
                    p = pos[_sm_below(st, k)]
                    a, b = n_nodes, n_nodes + 1
                    n_nodes += 2
                    if horizontal:
                        dx, dy = x0[c] + _sm_below(st, x1[c] - x0[c] + 1), p
                        x0[a], y0[a], x1[a], y1[a] = x0[c], y0[c], x1[c], p - 1
                        x0[b], y0[b], x1[b], y1[b] = x0[c], p + 1, x1[c], y1[c]
                        w_lo[n_w], w_hi[n_w] = x0[c], x1[c]
                    else:
                        dx, dy = p, y0[c] + _sm_below(st, y1[c] - y0[c] + 1)
                        x0[a], y0[a], x1[a], y1[a] = x0[c], y0[c], p - 1, y1[c]
                        x0[b], y0[b], x1[b], y1[b] = p + 1, y0[c], x1[c], y1[c]
                        w_lo[n_w], w_hi[n_w] = y0[c], y1[c]
                    kid[c, 0], kid[c, 1] = a, b
                    w_h[n_w], w_p[n_w], w_dx[n_w], w_dy[n_w] = horizontal, p, dx, dy
                    n_w += 1
                    door[dy + 1, dx + 1] = True
                    done = True
                    break
                sp -= 1
            elif pend[sp - 1] == -1:  # an inner chamber, first visit: a coin picks the child tried first
                first = 0 if (_sm_next(st) >> _U64(63)) != _U64(0) else 1
                pend[sp - 1] = kid[c, 1 - first]
                stack[sp], pend[sp] = kid[c, first], -1
                sp += 1
            elif pend[sp - 1] >= 0:  # the first child failed: the other
                nxt = pend[sp - 1]
                pend[sp - 1] = -2
                stack[sp], pend[sp] = nxt, -1
                sp += 1
            else:
                sp -= 1
        if not done:
            break
    # the leaves in generate's order (children[0] before children[1])
    leaf = np.empty(cap, np.int64)
    n_leaf = 0
    stack[0] = 0
    sp = 1
    while sp > 0:
        sp -= 1
        c = stack[sp]
        if kid[c, 0] == -1:
            leaf[n_leaf] = c
            n_leaf += 1
        else:
            stack[sp] = kid[c, 1]
            stack[sp + 1] = kid[c, 0]
            sp += 2
    if forest:
        while True:
            gx = _sm_below(st, n)
            gy = _sm_below(st, n)
            if gx == 0 and gy == 0:
                continue
            on_wall = False
            for i in range(n_w):
                if gx == w_dx[i] and gy == w_dy[i]:
                    continue
                if (w_h[i] and gy == w_p[i] and w_lo[i] <= gx <= w_hi[i]) or (
                    not w_h[i] and gx == w_p[i] and w_lo[i] <= gy <= w_hi[i]
                ):
                    on_wall = True
                    break
            if not on_wall:
                break
    else:
        gx, gy = n - 1, n - 1
    # rooms and doors form a tree: the path's rooms are unique; within a room, Manhattan distance
    nbr = np.full((n_leaf, n_w + 1), -1, np.int64)
    nbr_door = np.zeros((n_leaf, n_w + 1), np.int64)
    deg = np.zeros(n_leaf, np.int64)
    for i in range(n_w):
        if w_h[i]:
            ax, ay, bx, by = w_dx[i], w_dy[i] - 1, w_dx[i], w_dy[i] + 1
        else:
            ax, ay, bx, by = w_dx[i] - 1, w_dy[i], w_dx[i] + 1, w_dy[i]
        ra = _room_index(leaf, n_leaf, x0, y0, x1, y1, ax, ay)
        rb = _room_index(leaf, n_leaf, x0, y0, x1, y1, bx, by)
        nbr[ra, deg[ra]], nbr_door[ra, deg[ra]] = rb, i
        deg[ra] += 1
        nbr[rb, deg[rb]], nbr_door[rb, deg[rb]] = ra, i
        deg[rb] += 1
    src = _room_of_point(leaf, n_leaf, x0, y0, x1, y1, w_h, w_dx, w_dy, n_w, 0, 0)
    dst = _room_of_point(leaf, n_leaf, x0, y0, x1, y1, w_h, w_dx, w_dy, n_w, gx, gy)
    back_room = np.full(n_leaf, -2, np.int64)
    back_door = np.full(n_leaf, -1, np.int64)
    back_room[src] = -1
    queue = np.empty(n_leaf, np.int64)
    queue[0] = src
    head, tail = 0, 1
    while head < tail:
        r = queue[head]
        head += 1
        for e in range(deg[r]):
            nb = nbr[r, e]
            if back_room[nb] == -2:
                back_room[nb] = r
                back_door[nb] = nbr_door[r, e]
                queue[tail] = nb
                tail += 1
    if back_room[dst] == -2:
        return -1
    total = 0
    px, py = gx, gy
    r = dst
    while r != src:
        i = back_door[r]
        total += abs(px - w_dx[i]) + abs(py - w_dy[i])
        px, py = w_dx[i], w_dy[i]
        r = back_room[r]
    total += abs(px) + abs(py)  # to the start (0, 0)
    return total


def _room_index_py(leaf, n_leaf, x0, y0, x1, y1, x, y):
    """generate._room_of: the first leaf chamber holding cell (x, y)."""
    for i in range(n_leaf):
        c = leaf[i]
        if x0[c] <= x <= x1[c] and y0[c] <= y <= y1[c]:
            return i
    return -1


_room_index = _jit(_room_index_py)


def _room_of_point_py(leaf, n_leaf, x0, y0, x1, y1, w_h, w_dx, w_dy, n_w, x, y):
    """generate._tree_path_length's room(): a door cell counts as part of the room below or west of it."""
    for i in range(n_w):
        if x == w_dx[i] and y == w_dy[i]:
            if w_h[i]:
                return _room_index(leaf, n_leaf, x0, y0, x1, y1, x, y - 1)
            return _room_index(leaf, n_leaf, x0, y0, x1, y1, x - 1, y)
    return _room_index(leaf, n_leaf, x0, y0, x1, y1, x, y)


_room_of_point = _jit(_room_of_point_py)
maze_complexity = _jit(_maze_complexity_py)


# ---------------------------------------------------------------- world tables


def _world_tables_py(g, xmin, ymin, gx, gy, compass, base, wall, tree, sense, step, seen):
    """sim.sense_table and sim.transition_table of one maze in one pass, as World.from_mazes stores them.

    g: uint8 [h, w] grid of the extent (FREE 0, `wall`, `tree`); (gx, gy) the goal in maze coordinates;
    compass: goal slices of a north-facing agent. sense[(cell·4 + heading)] gets the sensor state (PAD_STATE
    -1 on the goal), step[pose·3 + action] the global pose reached (`base` = this task's first pose), and
    seen[state] is set for every state sensed at a free cell (World.state_sets).
    """
    h, w = g.shape
    hvx = np.array([0, 1, 0, -1], np.int64)  # sensors.HEADING_VECTORS
    hvy = np.array([1, 0, -1, 0], np.int64)
    # The range sensors' cells, as indices into a cell's 3 × 3 neighbourhood (dx + 1) + 3 (dy + 1), per
    # heading: left, front-left, front, front-right, right, back (lx, ly = -dy, dx).
    at = np.empty((4, 6), np.int64)
    for hd in range(4):
        dx, dy = hvx[hd], hvy[hd]
        lx, ly = -dy, dx
        ox = (lx, dx + lx, dx, dx - lx, -lx, -dx)
        oy = (ly, dy + ly, dy, dy - ly, -ly, -dy)
        for i in range(6):
            at[hd, i] = (ox[i] + 1) + 3 * (oy[i] + 1)
    wall_of = np.zeros(9, np.int64)  # this cell's neighbourhood: 1 where a wall, 2 where a tree
    gcx, gcy = gx - xmin, gy - ymin
    for y in range(h):
        for x in range(w):
            cell = y * w + x
            vx, vy = gx - (xmin + x), gy - (ymin + y)
            for oy_ in range(3):
                for ox_ in range(3):
                    nx, ny = x + ox_ - 1, y + oy_ - 1
                    nb = g[ny, nx] if 0 <= nx < w and 0 <= ny < h else 0
                    wall_of[ox_ + 3 * oy_] = (1 if nb == wall else 0) | (2 if nb == tree else 0)
            for hd in range(4):
                dx, dy = hvx[hd], hvy[hd]
                state = 0
                for i in range(6):
                    k = wall_of[at[hd, i]]
                    if k & 1:
                        state |= 1 << i  # WALL_BIT0 = 0
                    if k & 2:
                        state |= 1 << (10 + i)  # TREE_BIT0 = 10
                fx, fy = (0, 1) if compass else (dx, dy)
                f = vx * fx + vy * fy
                lft = vx * -fy + vy * fx
                sl = -1
                if f > 0 and -f <= lft and lft < f:
                    sl = 0
                if lft < 0 and lft <= f and f < -lft:
                    sl = 1
                if f < 0 and f < lft and lft <= -f:
                    sl = 2
                if lft > 0 and -lft < f and f <= lft:
                    sl = 3
                if sl >= 0:
                    state |= 1 << (6 + sl)  # GOAL_BIT0 = 6
                pose = cell * 4 + hd
                if x == gcx and y == gcy:
                    sense[pose] = -1
                    for a in range(3):
                        step[pose * 3 + a] = base + pose
                    continue
                sense[pose] = state
                if g[y, x] == 0:
                    seen[state] = True
                step[pose * 3] = base + cell * 4 + (hd + 3) % 4  # ACTION_LEFT
                step[pose * 3 + 1] = base + cell * 4 + (hd + 1) % 4  # ACTION_RIGHT
                ax, ay = x + dx, y + dy
                ahead_free = 0 <= ax < w and 0 <= ay < h and g[ay, ax] == 0
                step[pose * 3 + 2] = base + ((cell + dy * w + dx) * 4 + hd if ahead_free else pose)


world_tables = _jit(_world_tables_py)
