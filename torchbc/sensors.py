"""The agent's interface to a maze: sensor bits, actions, headings and padding (design §2).

This module is the one place where the layout is written down; the simulator,
the BCs, the learners, the figures and the maze CLI all read it from here.

A sensor state is an integer whose bits are (bit 0 first):

- 0-5, walls: left, front-left, front, front-right, right, back (egocentric);
- 6-9, goal: the goal lies in the front, right, back or left 90° slice
  (egocentric frame, the default), or in the north, east, south or west slice
  (compass frame, a domain option: ``GOAL_FRAMES``);
- 10-15, trees (forest domains only): the same six cells as the walls.

Headings are N=0, E=1, S=2, W=3 (``HEADING_VECTORS`` gives each as (dx, dy)),
actions are 0 turn left, 1 turn right, 2 forward. After an episode ends its
recorded states are ``PAD_STATE`` and its actions ``PAD_ACTION``.
"""

from __future__ import annotations

N_WALL_SENSORS = 6
N_GOAL_SENSORS = 4
N_TREE_SENSORS = 6
WALL_BIT0, GOAL_BIT0, TREE_BIT0 = 0, N_WALL_SENSORS, N_WALL_SENSORS + N_GOAL_SENSORS

LOCAL_NAMES = ("left", "front-left", "front", "front-right", "right", "back")
"""The six cells a wall (and tree) sensor looks at, in bit order."""
FRONT = LOCAL_NAMES.index("front")
GOAL_NAMES = ("front", "right", "back", "left")
"""The goal slices, in bit order (bit GOAL_BIT0 + i), in the egocentric frame."""
GOAL_FRAMES = ("egocentric", "compass")
"""How the goal slices are centred: on the heading (front/right/back/left) or on north (N/E/S/W)."""
COMPASS_GOAL_NAMES = ("north", "east", "south", "west")
"""The goal slices in bit order in the compass frame."""

N_ACTIONS = 3
ACTION_LEFT, ACTION_RIGHT, ACTION_FORWARD = 0, 1, 2
ACTION_NAMES = ("left", "right", "forward")
HEADINGS = ("N", "E", "S", "W")
HEADING_VECTORS = ((0, 1), (1, 0), (0, -1), (-1, 0))

PAD_STATE = -1
"""Recorded after an episode ends (and sensed on the goal, where it ends)."""
PAD_ACTION = N_ACTIONS
"""Recorded after an episode ends: one symbol past the real actions."""

SENSOR_COUNTS = (N_WALL_SENSORS + N_GOAL_SENSORS, N_WALL_SENSORS + N_GOAL_SENSORS + N_TREE_SENSORS)
"""Sensor counts of the two kinds of domain: without and with trees (10, 16)."""


def n_sensors(forest: bool) -> int:
    """Number of binary sensors of a domain: 10, or 16 with tree sensors."""
    return SENSOR_COUNTS[1] if forest else SENSOR_COUNTS[0]


def n_spirit_features(n_states: int) -> int:
    """Length of a SPIRIT vector: one entry per (sensor state, action)."""
    return n_states * N_ACTIONS


def front_blocked(state: int) -> bool:
    """Whether a sensor state says the cell ahead holds a wall or a tree (forward does not move)."""
    return bool((state >> (WALL_BIT0 + FRONT)) & 1 or (state >> (TREE_BIT0 + FRONT)) & 1)
