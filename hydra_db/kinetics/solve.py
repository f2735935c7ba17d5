"""First-passage times, committors and the dominant path on a RateNetwork, by sparse linear solves.

Everything here is one sparse LU solve (scipy.sparse.linalg.spsolve, SuperLU) on the embedded jump chain,
which is better scaled than the rate matrix itself: with P_ij = k_ij / k_i (k_i = sum_j k_ij the escape
rate) and the dwell time t_i = 1 / k_i,

* mean first-passage time to B (Kampen, Stochastic Processes in Physics and Chemistry, ch. XII; the
  equations PATHSAMPLE and pele's NGT solve by graph transformation, Wales, J. Chem. Phys. 130, 204111
  (2009)):  (I - P_NN) tau_N = t_N on the states N outside B, tau_B = 0;
  the MFPT from A is the Boltzmann (harmonic population) average of tau over A;
* forward committor q (probability of reaching B before A): (I - P_II) q_I = P_IB 1 on the intermediate
  states I, q_A = 0, q_B = 1;
* net reactive flux of transition path theory (Metzner, Schuette & Vanden-Eijnden, Multiscale Model. Simul.
  7, 1192 (2009)): under detailed balance the effective flux over a saddle from i to j is
  f_ij = p_i k_ij (q_j - q_i) when q_j > q_i. The dominant path is the path from A to B whose smallest
  saddle flux is largest (the widest path of the flux network, their "dominant reaction pathway"), found by
  a max-bottleneck Dijkstra search; between two minima joined by several saddles it takes the saddle with
  the most flux.

Graph transformation (NGT) is not used: every network here goes through the sparse LU. That is exact
arithmetic-wise only while the jump chain is well conditioned; the solve is checked by its residual
(``residual``) and KMC (kmc.py) checks it independently.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass

import numpy as np
from scipy import sparse
from scipy.sparse.linalg import spsolve

from .network import RateNetwork


@dataclass
class Solution:
    """MFPT (``ln_mfpt``: its log, finite even when exp overflows), per-state tau and committor, per-saddle
    net flux, the dominant path, and the relative residual of the two solves."""

    mfpt: float
    ln_mfpt: float
    tau: np.ndarray  # per state, in the network's time units times exp(-ln_rate_scale) already applied
    committor: np.ndarray
    hops: np.ndarray  # expected number of hops to B from each state (for the KMC budget)
    saddle_flux: dict[int, float]  # saddle id -> ln of the net reactive flux over it (normalised populations)
    ln_total_flux: float
    path_minima: list[int]
    path_saddles: list[int]
    ln_path_bottleneck: float
    residual: float


def jump_chain(net: RateNetwork) -> tuple[sparse.csr_matrix, np.ndarray]:
    """(P, dwell): P_ij = k_ij / k_i and t_i = 1 / k_i in the scaled units of ``net.rate``."""
    escape = net.escape
    dwell = 1.0 / escape
    return sparse.diags(dwell) @ net.rate, dwell


def _solve_restricted(P: sparse.csr_matrix, keep: np.ndarray, rhs: np.ndarray) -> tuple[np.ndarray, float]:
    """x with (I - P[keep, keep]) x = rhs, and its relative residual."""
    A = (sparse.identity(keep.size, format="csc") - P[keep][:, keep]).tocsc()
    x = np.atleast_1d(spsolve(A, rhs))
    scale = max(float(np.max(np.abs(rhs))), 1e-300)
    return x, float(np.max(np.abs(A @ x - rhs)) / scale) if keep.size else 0.0


def solve(net: RateNetwork) -> Solution:
    P, dwell = jump_chain(net)
    n = net.n
    in_sink = np.zeros(n, dtype=bool)
    in_sink[net.sink] = True
    in_source = np.zeros(n, dtype=bool)
    in_source[net.source] = True
    outside = np.flatnonzero(~in_sink)
    tau = np.zeros(n)
    tau[outside], res_tau = _solve_restricted(P, outside, dwell[outside])
    hops = np.zeros(n)
    hops[outside], _ = _solve_restricted(P, outside, np.ones(outside.size))
    committor = in_sink.astype(np.float64)
    middle = np.flatnonzero(~in_sink & ~in_source)
    res_q = 0.0
    if middle.size:
        rhs = np.asarray(P[middle][:, np.flatnonzero(in_sink)].sum(axis=1)).ravel()
        committor[middle], res_q = _solve_restricted(P, middle, rhs)
    committor = np.clip(committor, 0.0, 1.0) + 0.0  # rounding only (the exact solution lies in [0, 1]); no -0.0
    mean_tau = net.source_mean(tau)
    ln_mfpt = math.log(mean_tau) - net.ln_rate_scale
    flux, ln_total = reactive_flux(net, committor)
    path_m, path_s, bottleneck = dominant_path(net, committor, flux)
    return Solution(mfpt=math.exp(ln_mfpt) if ln_mfpt < 709.0 else math.inf, ln_mfpt=ln_mfpt,
                    tau=tau * math.exp(-net.ln_rate_scale), committor=committor, hops=hops, saddle_flux=flux,
                    ln_total_flux=ln_total, path_minima=path_m, path_saddles=path_s, ln_path_bottleneck=bottleneck,
                    residual=max(res_tau, res_q))


def reactive_flux(net: RateNetwork, committor: np.ndarray) -> tuple[dict[int, float], float]:
    """ln of the net reactive flux over each saddle (in the direction of increasing committor; -inf where the
    committor does not change), and ln of the total A -> B flux (out of A), in real time units."""
    flux = {}
    out_of_a = []
    in_source = np.zeros(net.n, dtype=bool)
    in_source[net.source] = True
    for sid, i, j, ln_ij, ln_ji in net.crossings:
        dq = committor[j] - committor[i]
        lo, ln_k = (i, ln_ij) if dq >= 0 else (j, ln_ji)
        flux[sid] = net.ln_pop[lo] + ln_k + math.log(abs(dq)) if dq != 0 else -math.inf
        for a, b, ln_ab in ((i, j, ln_ij), (j, i, ln_ji)):
            if in_source[a] and not in_source[b] and committor[b] > 0:
                out_of_a.append(net.ln_pop[a] + ln_ab + math.log(committor[b]))
    ln_total = -math.inf
    if out_of_a:
        top = max(out_of_a)
        ln_total = top + math.log(sum(math.exp(v - top) for v in out_of_a))
    return flux, ln_total


def dominant_path(net: RateNetwork, committor: np.ndarray, flux: dict[int, float]) -> tuple[list[int], list[int], float]:
    """The max-bottleneck path from A to B over saddles with committor increasing (module docstring):
    (minimum ids, saddle ids, ln of its smallest saddle flux)."""
    best_saddle: dict[tuple[int, int], tuple[float, int]] = {}  # (from, to) with q increasing -> (ln flux, saddle)
    for sid, i, j, _, _ in net.crossings:
        lo, hi = (i, j) if committor[j] >= committor[i] else (j, i)
        if committor[hi] == committor[lo]:
            continue
        if (lo, hi) not in best_saddle or flux[sid] > best_saddle[(lo, hi)][0]:
            best_saddle[(lo, hi)] = (flux[sid], sid)
    succ: dict[int, list[tuple[int, float, int]]] = {}
    for (lo, hi), (f, sid) in best_saddle.items():
        succ.setdefault(lo, []).append((hi, f, sid))
    width = np.full(net.n, -math.inf)
    prev: dict[int, tuple[int, int]] = {}
    heap = []
    for a in net.source:
        width[a] = math.inf
        heap.append((-math.inf, int(a)))
    heapq.heapify(heap)
    sink = set(int(b) for b in net.sink)
    done = np.zeros(net.n, dtype=bool)
    reached = None
    while heap:  # each state is settled once: at most n pops that do work, one push per arc
        neg_w, u = heapq.heappop(heap)
        if done[u]:
            continue
        done[u] = True
        if u in sink:
            reached = u
            break
        for v, f, sid in succ.get(u, ()):
            w = min(width[u], f)
            if w > width[v] and not done[v]:
                width[v] = w
                prev[v] = (u, sid)
                heapq.heappush(heap, (-w, v))
    if reached is None:
        return [], [], -math.inf
    states, saddles = [reached], []
    while states[-1] in prev:
        u, sid = prev[states[-1]]
        saddles.append(sid)
        states.append(u)
    return [int(net.ids[s]) for s in reversed(states)], list(reversed(saddles)), float(width[reached])
