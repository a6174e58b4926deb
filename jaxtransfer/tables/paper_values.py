"""The published tables, ``(mean, std)`` per table, system and row, as printed."""

LQR = {
    "temperature": {
        "pi_s_on_Pt": (-51123.05, 17246),
        "pi_lqr_on_Pt": (-904.00, 1624),
        "pi_t_on_Pt": (-904.01, 1624),
    },
    "spring_mass": {
        "pi_s_on_Pt": (-233.23, 53),
        "pi_lqr_on_Pt": (-2.33, 2),
        "pi_t_on_Pt": (-4.22, 5),
    },
    "pendulum": {
        "pi_s_on_Pt": (-271.66, 2),
        "pi_lqr_on_Pt": (-7.15, 8),
        "pi_t_on_Pt": (-7.61, 8.2),
    },
    "cartpole": {
        "pi_s_on_Pt": (40.4, 3),
        "pi_lqr_on_Pt": (500, 0),
        "pi_t_on_Pt": (500, 0),
    },
}

MPC = {
    "temperature": {
        "pi_s_on_Pt": (-36478.06, 15043),
        "pi_mpc_on_Pt": (-1138.50, 2075),
        "pi_t_on_Pt": (-533.23, 954),
    },
    "spring_mass": {
        "pi_s_on_Pt": (-208.92, 67),
        "pi_mpc_on_Pt": (-2.82, 3),
        "pi_t_on_Pt": (-4.56, 6),
    },
    "pendulum": {
        "pi_s_on_Pt": (-23.53, 24),
        "pi_mpc_on_Pt": (-7.29, 8),
        "pi_t_on_Pt": (-7.60, 8),
    },
    "cartpole": {
        "pi_s_on_Pt": (79, 16),
        "pi_mpc_on_Pt": (155, 45),
        "pi_t_on_Pt": (168, 48),
    },
}

_RL_SHARED = {
    "temperature": {"pi_s_on_Pt": (-51123.05, 17246), "pi_s_star": (-1076.92, 1597)},
    "spring_mass": {"pi_s_on_Pt": (-295.39, 70), "pi_s_star": (-281.33, 70)},
    "pendulum": {"pi_s_on_Pt": (-271.66, 2), "pi_s_star": (-271.66, 2)},
    "cartpole": {"pi_s_on_Pt": (56.8, 15.16), "pi_s_star": (486.1, 23.33)},
}

RL_KNOWN = {
    "temperature": {
        **_RL_SHARED["temperature"],
        "pi_t": (-904.02, 1624),
        "pi_t_minus": (-904.02, 1624),
        "pi_t_plus": (-904.02, 1624),
    },
    "spring_mass": {
        **_RL_SHARED["spring_mass"],
        "pi_t": (-2.50, 3),
        "pi_t_minus": (-2.46, 3),
        "pi_t_plus": (-2.48, 3.14),
    },
    "pendulum": {
        **_RL_SHARED["pendulum"],
        "pi_t": (-7.24, 8),
        "pi_t_minus": (-7.16, 8),
        "pi_t_plus": (-7.17, 8),
    },
    "cartpole": {
        **_RL_SHARED["cartpole"],
        "pi_t": (500.0, 0),
        "pi_t_minus": (500.0, 0),
        "pi_t_plus": (500.0, 0),
    },
}

RL_IDENTIFIED = {
    "temperature": {
        **_RL_SHARED["temperature"],
        "pi_t": (-904.02, 1624),
        "pi_t_minus": (-904.33, 1624),
        "pi_t_plus": (-904.02, 1624),
    },
    "spring_mass": {
        **_RL_SHARED["spring_mass"],
        "pi_t": (-171.15, 175),
        "pi_t_minus": (-110.60, 169),
        "pi_t_plus": (-134.11, 168.62),
    },
    "pendulum": {
        **_RL_SHARED["pendulum"],
        "pi_t": (-19.84, 7),
        "pi_t_minus": (-12.79, 8),
        "pi_t_plus": (-10.96, 8),
    },
    "cartpole": {
        **_RL_SHARED["cartpole"],
        "pi_t": (156.5, 88.67),
        "pi_t_minus": (500.0, 0),
        "pi_t_plus": (493.8, 18.6),
    },
}
