"""An independent NumPy transcription of the authors' ACC-era environments.

Written from the facts file (authors_code_facts.md sections 1-2), not from
jaxtransfer: the vector fields, the lagged trapezoid step with float32 state, the
new-state reward, the angle wrap after the reward, and cartpole's termination.
"""

import numpy as np


def temperature_field(x, u, F_A, F_B, a=-0.1, b=1.0):
    return F_A @ np.array([a * x[0]]) + F_B @ np.array([b * u[0]])


def spring_field(x, u, F_A, F_B, k=4.0, m=0.2, k_f=0.01):
    A = np.array([[0.0, 1.0], [-k / m, -k_f / m]])
    return F_A @ (A @ x) + F_B @ np.array([0.0, u[0] / m])


def pendulum_field(x, u, F_A, F_B, m=0.1, l=1.0, g=10.0, k_f=0.02):  # noqa: E741
    th, om = x
    ax = np.array([om, -(g / l) * np.sin(th) - k_f * om / (m * l**2)])
    bu = np.array([0.0, u[0] / (m * l**2)])
    return F_A @ ax + F_B @ bu


def cartpole_field(x, u, F_A, F_B, m_c=0.5, m_p=0.1, l=1.0, g=10.0, k_f=0.01):  # noqa: E741
    th, om, _, v = x
    den = m_c + m_p - m_p * np.cos(th) ** 2
    num = m_p * np.sin(th) * (g * np.cos(th) - l * om**2)
    dx_x = np.array(
        [
            om,
            (g / l) * np.sin(th) - k_f * om / (m_p * l**2) + np.cos(th) / l * num / den,
            v,
            num / den,
        ]
    )
    dx_u = np.array([0.0, np.cos(th) / l * u[0] / den, 0.0, u[0] / den])
    return F_A @ dx_x + F_B @ dx_u


FIELDS = {
    "temperature": temperature_field,
    "spring_mass": spring_field,
    "pendulum": pendulum_field,
    "cartpole": cartpole_field,
}
Q = {
    "temperature": np.eye(1),
    "spring_mass": np.eye(2),
    "pendulum": np.diag([10.0, 0.1]),
    "cartpole": np.diag([1.0, 0.1, 1e-5, 0.1]),
}


def paper_episode(name, x0, actions, F_A, F_B, dt=0.01):
    """Return ``(states after each step, rewards, done flags)`` of the authors' env."""
    x = np.asarray(x0, np.float32)
    dxdt = 0.0
    states, rewards, dones = [], [], []
    for n, u in enumerate(actions, start=1):
        u = np.asarray(u, np.float32)
        new_dxdt = FIELDS[name](x.astype(np.float64), u.astype(np.float64), F_A, F_B)
        x = (x + 0.5 * (dxdt + new_dxdt) * dt).astype(np.float32)
        dxdt = new_dxdt
        r = 1.0 if name == "cartpole" else -float(x @ Q[name] @ x)
        if name in ("pendulum", "cartpole"):
            x[0] = np.sign(x[0]) * (np.abs(x[0]) % (2 * np.pi))
        done = name == "cartpole" and (
            abs(x[0]) > 0.2095 or n >= 500 or abs(x[2]) > 2.4
        )
        states.append(x.copy())
        rewards.append(r)
        dones.append(done)
    return np.array(states), np.array(rewards), np.array(dones)
