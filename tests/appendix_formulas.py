"""The paper's Appendix (A.1)-(A.3) transcribed as printed, typographical errors included.

Used only to show, numerically, where the printed formulas differ from the derived model.
s_22 = sin(2 q2), s_223 = sin(2 q2 + q3), s_2233 = sin(2 q2 + 2 q3), and so forth.
"""

import numpy as np


def _trig(q):
    q1, q2, q3, q4 = q
    s = {
        "22": np.sin(2 * q2),
        "223": np.sin(2 * q2 + q3),
        "2233": np.sin(2 * q2 + 2 * q3),
        "22334": np.sin(2 * q2 + 2 * q3 + q4),
        "2234": np.sin(2 * q2 + q3 + q4),
        "223344": np.sin(2 * (q2 + q3 + q4)),
        "23": np.sin(q2 + q3),
        "234": np.sin(q2 + q3 + q4),
        "3": np.sin(q3),
        "4": np.sin(q4),
    }
    c = {"2": np.cos(q2), "23": np.cos(q2 + q3), "234": np.cos(q2 + q3 + q4), "3": np.cos(q3),
         "4": np.cos(q4)}
    return s, c


def gravity(m, l, g, q):
    _, c = _trig(q)
    m1, m2, m3, m4 = m
    l1, l2, l3, l4 = l
    g2 = ((m2 / 2 + m3 + m4) * g * l2 * c["2"] + (m3 / 2 + m4) * g * l3 * c["23"]
          + m4 * g * l4 * c["234"] / 2)
    g3 = (m3 / 2 + m4) * g * l3 * c["23"] + m4 * g * l4 * c["234"] / 2
    g4 = m4 * g * l4 * c["234"] / 2
    return np.array([0.0, g2, g3, g4])


def mass_matrix(m, l, q):
    _, c = _trig(q)
    m1, m2, m3, m4 = m
    l1, l2, l3, l4 = l
    M = np.zeros((4, 4))
    M[0, 0] = (2 / 3 * m1 * l1**2 + (m2 * l2**2 / 3 + m3 * l2**2 + m4 * l2**2) * c["2"] ** 2
               + (m3 * l3**2 / 3 + m4 * l3**2) * c["23"] ** 2 + m4 * l4**2 / 3 * c["234"] ** 2
               + (m3 * l3 * l2 + 2 * m4 * l3 * l2) * c["23"] * c["2"]
               + m4 * l4 * l3 * c["234"] * c["23"] + m4 * l4 * l2 * c["234"] * c["2"])
    M[1, 1] = (m2 * l2**2 / 3 + m3 * l2**2 + m3 * l3**2 / 3 + m4 * l3**2 + m4 * l2**2
               + m4 * l4**2 / 3 + m4 * l4 * l2 + m4 * l3 * l4 * c["4"]
               + (m3 * l3 * l2 + 2 * m4 * l3 * l2) * c["3"])
    M[2, 2] = m3 * l3**2 / 3 + m4 * l3**2 + m4 * l4**2 / 3 + m4 * l3 * l4 * c["4"]
    M[3, 3] = m4 * l4**2 / 3
    M[1, 2] = M[2, 1] = (m3 * l3**2 / 3 + m4 * l3**2 + m4 * l4 * l2 / 2 + m4 * l4**2 / 3
                         + (m3 * l3 * l2 / 2 + m4 * l2 * l3) * c["3"] + m4 * l4 * l3 * c["4"])
    M[1, 3] = M[3, 1] = m4 * l4 * l2 / 2 + m4 * l4**2 / 3 + m4 * l4 * l3 * c["4"] / 2
    M[2, 3] = M[3, 2] = m4 * l4**2 / 3 + m4 * l4 * l3 * c["4"] / 2
    return M


def coriolis(m, l, q, qd):
    s, c = _trig(q)
    m1, m2, m3, m4 = m
    l1, l2, l3, l4 = l
    d1, d2, d3, d4 = qd
    C = np.zeros(4)
    C[0] = ((-m2 * l2**2 / 3 * s["22"] - m3 * l2**2 * s["22"] - m3 * l2 * l3 * s["223"]
             - m4 * l3**2 / 3 * s["2233"] - m4 * l3**2 * s["2233"] - m4 * l2**2 * s["22"]) * d1 * d2
            + (-2 * m4 * l2 * l3 * s["223"] - m4 * l4 * l3 * s["22334"] - m4 * l4 * l2 * s["2234"]
               - m4 * l4**2 / 3 * s["223344"]) * d1 * d3
            + (-m4 * l2 * l3 * s["23"] * c["2"] - m3 * l3**2 / 3 * s["2233"]
               - m4 * l3**2 * s["2233"] - 2 * m4 * l3 * l2 * s["23"] * c["2"]
               - m4 * l3 * l4 * s["22334"]) * d1 * d4
            + (-m4 * l4 * l3 * s["234"] * c["23"] - m4 * l4 * l2 * s["234"] * c["2"]
               - m4 * l4**2 / 3 * s["223344"]) * d1 * d4)
    C[1] = ((m2 * l2**2 / 6 * s["22"] + m3 * l2**2 / 2 * s["22"] + m3 * l2 * l3 / 2 * s["223"]
             + m4 * l3**2 / 6 * s["2233"] + m4 * l2**2 / 2 * s["2233"]) * d1**2
            + (m4 * l2**2 / 2 * s["22"] + m4 * l2 * l3 * s["223"] + m4 * l4 * l3 / 2 * s["22334"]
               + m4 * l2 * l4 / 2 * s["2234"]) * d1**2
            + (m4 * l4**2 / 6 * s["223344"]) * d1**2
            + (-m3 * l2 * l3 / 2 * s["3"] - m4 * l3 * l2 * s["3"]) * d3**2
            + (-m4 * l4 * l3 / 2 * s["4"]) * d4**2 + (-m4 * l3 * l4 * s["4"]) * d2 * d4
            + (-m3 * l3 * l2 * s["3"] - 2 * m4 * l3 * l2 * s["3"]) * d2 * d3
            + (-m4 * l3 * l4 * s["4"]) * d3 * d4)
    C[2] = ((m3 * l2 * l3 / 2 * s["23"] * c["2"] + m3 * l3**2 / 6 * s["2233"]
             + m4 * l3**2 / 2 * s["2233"] + m4 * l2 * l3 * s["23"] * c["2"]
             + m4 * l4 * l3 / 2 * s["22334"]) * d1**2
            + (m4 * l4 * l2 / 2 * s["234"] * c["2"] + m4 * l4**2 / 6 * s["223344"]) * d1**2
            + (m3 * l2 * l3 / 2 * s["3"] + m4 * l3 * l2 * s["3"]) * d2**2
            + (-m4 * l3 * l4 * s["4"]) * d2 * d4 + (-m4 * l3 * l4 / 2 * s["4"]) * d4**2
            + (-m4 * l4 * l3 * s["4"]) * d3 * d4)
    C[3] = ((m4 * l4 * l3 / 2 * s["234"] * c["23"] + m4 * l4 * l2 / 2 * s["234"] * c["2"]
             + m4 * l4**2 / 6 * s["223344"]) * d1**2 + (m4 * l4 * l3 / 2 * s["4"]) * d2**2
            + (m4 * l4 * l3 / 2 * s["4"]) * d3**2 + (m4 * l4 * l3 * s["4"]) * d3 * d4)
    return C


def derived_mass_matrix(m, l, q):
    """A second, hand derivation of M (docs/model.md), independent of the autodiff one."""
    _, c = _trig(q)
    m1, m2, m3, m4 = m
    l1, l2, l3, l4 = l
    c34 = np.cos(q[2] + q[3])
    M = np.zeros((4, 4))
    rho2, rho3, rho4 = l2 * c["2"], l3 * c["23"], l4 * c["234"]
    a, b, d = rho2, rho2 + rho3, rho2 + rho3 + rho4
    M[0, 0] = (2 / 3 * m1 * l1**2 + m2 * a**2 / 3 + m3 * (a**2 + a * b + b**2) / 3
               + m4 * (b**2 + b * d + d**2) / 3)
    M[1, 1] = (m2 * l2**2 / 3 + m3 * (l2**2 + l3**2 / 3 + l2 * l3 * c["3"])
               + m4 * (l2**2 + l3**2 + l4**2 / 3 + 2 * l2 * l3 * c["3"] + l2 * l4 * c34
                       + l3 * l4 * c["4"]))
    M[1, 2] = M[2, 1] = (m3 * (l3**2 / 3 + l2 * l3 * c["3"] / 2)
                         + m4 * (l3**2 + l4**2 / 3 + l2 * l3 * c["3"] + l2 * l4 * c34 / 2
                                 + l3 * l4 * c["4"]))
    M[1, 3] = M[3, 1] = m4 * (l4**2 / 3 + l2 * l4 * c34 / 2 + l3 * l4 * c["4"] / 2)
    M[2, 2] = m3 * l3**2 / 3 + m4 * (l3**2 + l4**2 / 3 + l3 * l4 * c["4"])
    M[2, 3] = M[3, 2] = m4 * (l4**2 / 3 + l3 * l4 * c["4"] / 2)
    M[3, 3] = m4 * l4**2 / 3
    return M
