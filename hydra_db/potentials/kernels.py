"""Numba kernels of the soft-disk potential (Moakler & Newhall, Eq. 2).

Pair law, r = |x_i - x_j| (minimum image in a periodic box), sigma = R_i + R_j:

    phi(r) = epsilon * (1 - r/sigma)**alpha        for r < sigma, else 0
    phi'(r) = -epsilon * alpha / sigma * (1 - r/sigma)**(alpha-1)
    phi''(r) = epsilon * alpha * (alpha-1) / sigma**2 * (1 - r/sigma)**(alpha-2)

Wall law (walled boxes), D = distance of a disk centre from a wall at 0 or L on each axis:

    epsilon * (1 - D/R_i)**alpha                    for D < R_i

The wall law is continued smoothly for D < 0 (centre beyond the wall), so a descent that overshoots is
pushed back rather than meeting a discontinuity.

Arrays: images ``X`` are ``(m, n*dim)`` rows of flat positions ``[x0, y0, x1, y1, ...]``; ``radii`` is
``(n,)``; ``box`` is ``(dim,)``. Every kernel fills caller-owned outputs in place. ``periodic`` and the
neighbour method are plain arguments, so one compiled kernel serves every system.

Neighbour search: ``_energy_gradient_all_pairs`` loops over all n(n-1)/2 pairs (fastest for small n);
``_energy_gradient_cells`` rebuilds a linked-cell list per image (cell side >= the largest sigma) and
visits each cell's own pairs plus a half shell of neighbour cells, so each pair is seen once and the
cost is O(n). A periodic cell list needs at least 3 cells per side (else a neighbour cell would be
visited twice); the Python wrapper falls back to all pairs below that.
"""

from __future__ import annotations

import math

import numba
import numpy as np


@numba.njit(cache=True)
def _min_image(d, side, inv_side):
    # nearest image of any coordinate difference; floor(t + 0.5) is rint without banker's rounding
    return d - side * math.floor(d * inv_side + 0.5)


@numba.njit(cache=True, inline="always")
def _near_image(d, side, half, periodic):
    # nearest image of a difference of two *wrapped* coordinates (|d| < side): one conditional shift,
    # much cheaper than floor() in the pair loop. Identity for walled boxes.
    if periodic:
        if d > half:
            return d - side
        if d < -half:
            return d + side
    return d


@numba.njit(cache=True, inline="always")
def _pair_law(r2, sigma, alpha, epsilon):
    """(phi(r), phi'(r)/r) of a pair in contact, r2 = r**2 < sigma**2.

    Scalar-only on purpose: numba helpers that take arrays pay reference counting per call, which made
    the pair loop ten times slower."""
    r = math.sqrt(r2)
    overlap = 1.0 - r / sigma
    if r == 0.0:  # coincident centres: the force direction is undefined; check_positions rejects them
        return epsilon * overlap**alpha, 0.0
    if alpha == 2.0:
        return epsilon * overlap * overlap, -2.0 * epsilon * overlap / (sigma * r)
    return epsilon * overlap**alpha, -alpha * epsilon * overlap ** (alpha - 1.0) / (sigma * r)


@numba.njit(cache=True)
def _wrap_into(x, w, box, periodic):
    """w = x mapped into [0, L) per axis (a copy for walled boxes): pair differences of w lie in (-L, L)."""
    dim = box.shape[0]
    if not periodic:
        w[:] = x
        return
    for q in range(x.shape[0]):
        side = box[q % dim]
        w[q] = x[q] - side * math.floor(x[q] / side)


@numba.njit(cache=True)
def _wall_energy_gradient(x, g, radii, box, alpha, epsilon):
    """Add every disk's wall terms into g (flat); return their energy."""
    dim = box.shape[0]
    e_total = 0.0
    for i in range(radii.shape[0]):
        R = radii[i]
        for a in range(dim):
            q = x[i * dim + a]
            for wall in range(2):
                # distance to the wall at 0 is q (dD/dq = +1); to the wall at L it is L - q (dD/dq = -1)
                D = q if wall == 0 else box[a] - q
                if D < R:
                    overlap = 1.0 - D / R
                    e_total += epsilon * overlap**alpha
                    dphi = -alpha * epsilon * overlap ** (alpha - 1.0) / R
                    g[i * dim + a] += dphi if wall == 0 else -dphi
    return e_total


@numba.njit(cache=True)
def _finish(x, g, radii, box, walls, alpha, epsilon, free_mask, e):
    """Add the walls, zero the pinned DOF and return the total energy of one image."""
    if walls:
        e += _wall_energy_gradient(x, g, radii, box, alpha, epsilon)
    for q in range(g.shape[0]):
        if not free_mask[q]:
            g[q] = 0.0
    return e


@numba.njit(cache=True)
def _energy_gradient_all_pairs(X, E, G, radii, box, periodic, walls, alpha, epsilon, free_mask, w):
    if box.shape[0] == 2:
        _all_pairs_body(X, E, G, radii, box, periodic, walls, alpha, epsilon, free_mask, 2, w)
    else:
        _all_pairs_body(X, E, G, radii, box, periodic, walls, alpha, epsilon, free_mask, 3, w)


@numba.njit(cache=True, inline="always")
def _all_pairs_body(X, E, G, radii, box, periodic, walls, alpha, epsilon, free_mask, dim, w):
    """Fill E (m,) and G (m, ndof) by a double loop over all pairs.

    The pair body is repeated in _cells_body on purpose: running all pairs through the cell kernel (one
    cell) costs 20% at n = 24 (1.26 vs 1.03 us), and a helper taking the arrays costs 10x (reference
    counting per call)."""
    n = radii.shape[0]
    three = dim == 3
    Lx, Ly = box[0], box[1]
    Lz = box[2] if three else 1.0
    hx, hy, hz = 0.5 * Lx, 0.5 * Ly, 0.5 * Lz
    for k in range(X.shape[0]):
        g = G[k]
        g[:] = 0.0
        e = 0.0
        _wrap_into(X[k], w, box, periodic)
        for i in range(n - 1):
            xi, yi = w[i * dim], w[i * dim + 1]
            zi = w[i * dim + 2] if three else 0.0
            Ri = radii[i]
            for j in range(i + 1, n):
                dx = _near_image(xi - w[j * dim], Lx, hx, periodic)
                dy = _near_image(yi - w[j * dim + 1], Ly, hy, periodic)
                dz = _near_image(zi - w[j * dim + 2], Lz, hz, periodic) if three else 0.0
                sigma = Ri + radii[j]
                r2 = dx * dx + dy * dy + dz * dz
                if r2 < sigma * sigma:
                    pe, c = _pair_law(r2, sigma, alpha, epsilon)
                    e += pe
                    g[i * dim] += c * dx
                    g[i * dim + 1] += c * dy
                    g[j * dim] -= c * dx
                    g[j * dim + 1] -= c * dy
                    if three:
                        g[i * dim + 2] += c * dz
                        g[j * dim + 2] -= c * dz
        E[k] = _finish(X[k], g, radii, box, walls, alpha, epsilon, free_mask, e)


def half_shell_offsets(dim: int) -> np.ndarray:
    """Cell offsets in {-1,0,1}^dim that are lexicographically positive: with the cell itself, each
    neighbouring pair of cells is visited exactly once. Shape (3**dim // 2, dim)."""
    grid = np.array(np.meshgrid(*([[-1, 0, 1]] * dim), indexing="ij")).reshape(dim, -1).T
    positive = [o for o in grid if tuple(o) > (0,) * dim]
    return np.array(positive, dtype=np.int64)


@numba.njit(cache=True)
def _cell_coords(x, i, dim, box, n_cells, periodic, cell):
    """Integer cell coordinates of particle i (wrapped for periodic, clamped for walls)."""
    for a in range(dim):
        q = x[i * dim + a]
        if periodic:
            q = q - box[a] * math.floor(q / box[a])
        c = int(q / box[a] * n_cells[a])
        if c < 0:
            c = 0
        elif c >= n_cells[a]:
            c = n_cells[a] - 1
        cell[a] = c


@numba.njit(cache=True)
def _build_cells(x, dim, box, n_cells, strides, periodic, head, nxt, cell):
    head[:] = -1
    for i in range(nxt.shape[0]):
        _cell_coords(x, i, dim, box, n_cells, periodic, cell)
        flat = 0
        for a in range(dim):
            flat += cell[a] * strides[a]
        nxt[i] = head[flat]
        head[flat] = i


@numba.njit(cache=True)
def _cell_workspace(n, dim, n_cells):
    """Row-major strides, cell count, and the linked-list arrays (head per cell, next per particle), plus two cell
    coordinate vectors. Kernels hold one per potential (kernel_scratch); contact searches make their own."""
    strides = np.empty(dim, dtype=np.int64)
    total = 1
    for a in range(dim - 1, -1, -1):
        strides[a] = total
        total *= n_cells[a]
    return (strides, total, np.empty(total, dtype=np.int64), np.empty(n, dtype=np.int64),
            np.empty(dim, dtype=np.int64), np.empty(dim, dtype=np.int64))


@numba.njit(cache=True)
def _unflatten(flat, strides, c):
    for a in range(strides.shape[0]):
        c[a] = flat // strides[a]
        flat -= c[a] * strides[a]


@numba.njit(cache=True)
def _neighbour_cell(c, off, dim, n_cells, strides, periodic):
    """Flat index of cell c + off, or -1 when it lies outside a walled box."""
    flat = 0
    for a in range(dim):
        q = c[a] + off[a]
        if q < 0 or q >= n_cells[a]:
            if not periodic:
                return -1
            q = q % n_cells[a]
        flat += q * strides[a]
    return flat


@numba.njit(cache=True)
def _energy_gradient_cells(X, E, G, radii, box, periodic, walls, alpha, epsilon, free_mask, n_cells, offsets,
                           scratch):
    """Fill E and G with a linked-cell list rebuilt for each image. Cell side >= max sigma."""
    if box.shape[0] == 2:
        _cells_body(X, E, G, radii, box, periodic, walls, alpha, epsilon, free_mask, n_cells, offsets, 2, scratch)
    else:
        _cells_body(X, E, G, radii, box, periodic, walls, alpha, epsilon, free_mask, n_cells, offsets, 3, scratch)


@numba.njit(cache=True, inline="always")
def _cells_body(X, E, G, radii, box, periodic, walls, alpha, epsilon, free_mask, n_cells, offsets, dim, scratch):
    three = dim == 3
    Lx, Ly = box[0], box[1]
    Lz = box[2] if three else 1.0
    hx, hy, hz = 0.5 * Lx, 0.5 * Ly, 0.5 * Lz
    w, strides, total, head, nxt, cell, c = scratch
    for k in range(X.shape[0]):
        g = G[k]
        g[:] = 0.0
        e = 0.0
        _wrap_into(X[k], w, box, periodic)
        _build_cells(w, dim, box, n_cells, strides, periodic, head, nxt, cell)
        for flat in range(total):
            if head[flat] < 0:
                continue
            _unflatten(flat, strides, c)
            # o = -1: pairs inside this cell; o >= 0: pairs with one cell of the half shell
            for o in range(-1, offsets.shape[0]):
                other = flat if o < 0 else _neighbour_cell(c, offsets[o], dim, n_cells, strides, periodic)
                if other < 0:
                    continue
                i = head[flat]
                while i >= 0:
                    xi, yi = w[i * dim], w[i * dim + 1]
                    zi = w[i * dim + 2] if three else 0.0
                    Ri = radii[i]
                    j = nxt[i] if o < 0 else head[other]
                    while j >= 0:
                        dx = _near_image(xi - w[j * dim], Lx, hx, periodic)
                        dy = _near_image(yi - w[j * dim + 1], Ly, hy, periodic)
                        dz = _near_image(zi - w[j * dim + 2], Lz, hz, periodic) if three else 0.0
                        sigma = Ri + radii[j]
                        r2 = dx * dx + dy * dy + dz * dz
                        if r2 < sigma * sigma:
                            pe, cf = _pair_law(r2, sigma, alpha, epsilon)
                            e += pe
                            g[i * dim] += cf * dx
                            g[i * dim + 1] += cf * dy
                            g[j * dim] -= cf * dx
                            g[j * dim + 1] -= cf * dy
                            if three:
                                g[i * dim + 2] += cf * dz
                                g[j * dim + 2] -= cf * dz
                        j = nxt[j]
                    i = nxt[i]
        E[k] = _finish(X[k], g, radii, box, walls, alpha, epsilon, free_mask, e)


@numba.njit(cache=True)
def _contacts_cells(x, radii, box, periodic, n_cells, offsets):
    """(k, 2) contact pairs (i < j, r < sigma), unsorted, through a cell list. One cell (n_cells all 1) and
    no offsets is the all-pairs search; contacts are not a hot path, so one routine serves both."""
    n = radii.shape[0]
    dim = box.shape[0]
    inv_box = 1.0 / box
    strides, total, head, nxt, cell, c = _cell_workspace(n, dim, n_cells)
    _build_cells(x, dim, box, n_cells, strides, periodic, head, nxt, cell)
    cap = 4 * n + 16
    pairs = np.empty((cap, 2), dtype=np.int64)
    count = 0
    for flat in range(total):
        if head[flat] < 0:
            continue
        _unflatten(flat, strides, c)
        for o in range(-1, offsets.shape[0]):
            other = flat if o < 0 else _neighbour_cell(c, offsets[o], dim, n_cells, strides, periodic)
            if other < 0:
                continue
            i = head[flat]
            while i >= 0:
                j = nxt[i] if o < 0 else head[other]
                while j >= 0:
                    sigma = radii[i] + radii[j]
                    r2 = 0.0
                    for a in range(dim):
                        d = x[i * dim + a] - x[j * dim + a]
                        if periodic:
                            d = _min_image(d, box[a], inv_box[a])
                        r2 += d * d
                    if r2 < sigma * sigma:
                        if count == cap:
                            grown = np.empty((2 * cap, 2), dtype=np.int64)
                            grown[:cap] = pairs
                            pairs = grown
                            cap *= 2
                        pairs[count, 0] = min(i, j)
                        pairs[count, 1] = max(i, j)
                        count += 1
                    j = nxt[j]
                i = nxt[i]
    return pairs[:count].copy()


@numba.njit(cache=True)
def _dense_from_coo(rows, cols, vals, n):
    """The (n, n) matrix of COO triplets (duplicates summed): the dense Hessian is the sparse one's entries."""
    H = np.zeros((n, n))
    for k in range(rows.shape[0]):
        H[rows[k], cols[k]] += vals[k]
    return H


@numba.njit(cache=True)
def _wall_contacts(x, radii, box):
    """(k, 3) rows (particle, axis, side) with side 0 for the wall at 0 and 1 for the wall at L."""
    n = radii.shape[0]
    dim = box.shape[0]
    out = np.empty((2 * n * dim, 3), dtype=np.int64)
    count = 0
    for i in range(n):
        for a in range(dim):
            q = x[i * dim + a]
            if q < radii[i]:
                out[count, 0] = i
                out[count, 1] = a
                out[count, 2] = 0
                count += 1
            if box[a] - q < radii[i]:
                out[count, 0] = i
                out[count, 1] = a
                out[count, 2] = 1
                count += 1
    return out[:count].copy()


@numba.njit(cache=True)
def _rattlers(n, dim, pairs, wall_particles):
    """Recursive rattler removal: a particle with fewer than dim+1 contacts (pairs + walls) is a rattler;
    removing it lowers its neighbours' counts, which can make them rattlers in turn."""
    count = np.zeros(n, dtype=np.int64)
    for p in range(pairs.shape[0]):
        count[pairs[p, 0]] += 1
        count[pairs[p, 1]] += 1
    for w in range(wall_particles.shape[0]):
        count[wall_particles[w]] += 1
    rattler = np.zeros(n, dtype=np.bool_)
    changed = True
    while changed:
        changed = False
        for i in range(n):
            if not rattler[i] and count[i] < dim + 1:
                rattler[i] = True
                changed = True
                for p in range(pairs.shape[0]):
                    a = pairs[p, 0]
                    b = pairs[p, 1]
                    if a == i and not rattler[b]:
                        count[b] -= 1
                    elif b == i and not rattler[a]:
                        count[a] -= 1
    return rattler


def kernel_scratch(n: int, dim: int, n_cells: np.ndarray) -> tuple:
    """Work arrays of one potential's kernel, allocated once so that no kernel call allocates: the wrapped
    image (ndof), then the cell list's strides, cell count, head per cell, next per particle, and two cell
    coordinate vectors. Kernels run with the GIL held, so one potential never runs two kernels at once."""
    return (np.empty(n * dim),) + tuple(_cell_workspace(n, dim, np.asarray(n_cells, dtype=np.int64)))


@numba.njit(cache=True)
def soft_disks_kernel(X, E, G, args):
    """The protocol's ``numba_kernel`` entry point: ``args`` is the tuple built by SoftDisks.numba_kernel,
    (radii, box, periodic, walls, alpha, epsilon, free_mask, use_cells, n_cells, offsets, scratch)."""
    radii, box, periodic, walls, alpha, epsilon, free_mask, use_cells, n_cells, offsets, scratch = args
    if use_cells:
        _energy_gradient_cells(X, E, G, radii, box, periodic, walls, alpha, epsilon, free_mask, n_cells, offsets,
                               scratch)
    else:
        _energy_gradient_all_pairs(X, E, G, radii, box, periodic, walls, alpha, epsilon, free_mask, scratch[0])


@numba.njit(cache=True)
def _hessian_coo(x, pairs, radii, box, periodic, walls, alpha, epsilon, free_pos):
    """The free-DOF Hessian as COO triplets (rows, cols, values; duplicates to be summed), O(pairs) memory.

    ``free_pos[q]`` is the row of DOF q among the free DOF, -1 for a pinned DOF. Each pair gives the blocks +K
    at (i,i), (j,j) and -K at (i,j), (j,i) with K = phi'' u u^T + phi'/r (I - u u^T); each wall overlap adds
    phi'' on its particle's diagonal. The dense Hessian is built from the same triplets (_dense_from_coo)."""
    n = radii.shape[0]
    dim = box.shape[0]
    inv_box = 1.0 / box
    cap = 4 * dim * dim * pairs.shape[0] + (2 * n * dim if walls else 0)
    rows = np.empty(cap, dtype=np.int64)
    cols = np.empty(cap, dtype=np.int64)
    vals = np.empty(cap)
    count = 0
    u = np.empty(dim)
    for p in range(pairs.shape[0]):
        i = pairs[p, 0]
        j = pairs[p, 1]
        sigma = radii[i] + radii[j]
        r2 = 0.0
        for a in range(dim):
            d = x[i * dim + a] - x[j * dim + a]
            if periodic:
                d = _min_image(d, box[a], inv_box[a])
            u[a] = d
            r2 += d * d
        if r2 >= sigma * sigma or r2 == 0.0:
            continue
        r = math.sqrt(r2)
        for a in range(dim):
            u[a] /= r
        overlap = 1.0 - r / sigma
        dphi = -epsilon * alpha * overlap ** (alpha - 1.0) / sigma
        d2phi = epsilon * alpha * (alpha - 1.0) * overlap ** (alpha - 2.0) / (sigma * sigma)
        for a in range(dim):
            for b in range(dim):
                k = (d2phi - dphi / r) * u[a] * u[b]
                if a == b:
                    k += dphi / r
                for side in range(4):  # (i,i) +K, (j,j) +K, (i,j) -K, (j,i) -K
                    ra = (i if side == 0 or side == 2 else j) * dim + a
                    cb = (i if side == 0 or side == 3 else j) * dim + b
                    fr = free_pos[ra]
                    fc = free_pos[cb]
                    if fr < 0 or fc < 0:
                        continue
                    rows[count] = fr
                    cols[count] = fc
                    vals[count] = k if side < 2 else -k
                    count += 1
    if walls:
        for i in range(n):
            R = radii[i]
            for a in range(dim):
                q = x[i * dim + a]
                f = free_pos[i * dim + a]
                if f < 0:
                    continue
                for wall in range(2):
                    D = q if wall == 0 else box[a] - q
                    if D < R:
                        overlap = 1.0 - D / R
                        rows[count] = f
                        cols[count] = f
                        vals[count] = epsilon * alpha * (alpha - 1.0) * overlap ** (alpha - 2.0) / (R * R)
                        count += 1
    return rows[:count].copy(), cols[:count].copy(), vals[:count].copy()
