"""Numbers published in the thesis's chapter 5, for the sweep report to print beside ours.

Source: ``/work/shared/reference/thesis.txt``, section 5.1.1 and 5.2 (lines 816–893):

- Table 5.2, "Shared data package and computation time of sharing methods under different
  prediction horizons for 2 robot position swap scenario" (``swap2``);
- Table 5.3, the same for the narrow passage scenario, at SNR 0 and 1 (``narrow_passage``);
- Table 5.4, the same for the regular pentagon formation (``pentagon``; position sharing
  "NA", stored as ``None``);
- Table 5.5, "Comparison of Trajectory Sampled MPC method with BVC" (four-robot swap,
  ``swap4``).

The thesis's sampled trajectory sharing is exponential sampling with rate R = 2, the method
called ``exp2`` in the sweep. Its computation times are CasADi/IPOPT solves of the nonlinear
program, per robot and control step, on an Intel i7 at 2.4 GHz.

Tables 5.2 and 5.4 do not state a noise level; they are keyed here by noise 0, the level the
report compares them with. Table 5.5 does not state the horizon or noise of its MPC row; the
report compares it with ``exp2`` at N = 20 (Table 5.1's default) and noise 0.

Layout: ``packages[horizon][method]`` is the number of states in one message;
``comp_time_ms[(horizon, noise)][method]`` the average computation time in ms.
"""

TABLE_5_2 = {
    "scenario": "swap2",
    "packages": {
        20: {"position": 1, "full": 21, "exp2": 6},
        40: {"position": 1, "full": 41, "exp2": 7},
    },
    "comp_time_ms": {
        (20, 0): {"position": 39.12, "full": 37.11, "exp2": 35.95},
        (40, 0): {"position": 86.21, "full": 71.92, "exp2": 66.04},
    },
}

TABLE_5_3 = {
    "scenario": "narrow_passage",
    "packages": {
        40: {"position": 1, "full": 41, "exp2": 7},
        60: {"position": 1, "full": 61, "exp2": 7},
        70: {"position": 1, "full": 71, "exp2": 8},
    },
    "comp_time_ms": {
        (40, 0): {"position": 135.50, "full": 172.61, "exp2": 96.74},
        (40, 1): {"position": 127.32, "full": 109.57, "exp2": 82.21},
        (60, 0): {"position": 199.15, "full": 263.18, "exp2": 195.83},
        (60, 1): {"position": 162.22, "full": 187.71, "exp2": 131.13},
        (70, 0): {"position": 275.58, "full": 385.72, "exp2": 258.67},
        (70, 1): {"position": 187.78, "full": 211.18, "exp2": 163.56},
    },
}

TABLE_5_4 = {
    "scenario": "pentagon",
    "packages": {
        20: {"position": 1, "full": 21, "exp2": 6},
        40: {"position": 1, "full": 41, "exp2": 7},
    },
    "comp_time_ms": {
        (20, 0): {"position": None, "full": 48.83, "exp2": 31.19},
        (40, 0): {"position": None, "full": 93.62, "exp2": 56.30},
    },
}

TABLE_5_5 = {
    "scenario": "swap4",
    "mpc": {"method": "exp2", "horizon": 20, "noise": 0},
    "rows": {
        "exp2": {"path_m": 7.717, "travel_time_s": 14.7, "comp_time_ms": 35.0},
        "bvc": {"path_m": 8.512, "travel_time_s": 16.2, "comp_time_ms": 3.7},
    },
}
