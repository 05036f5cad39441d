//! The first layer's loops by hand (projections, their gradients, the dense inputs' sparse
//! product), compiled for AVX-512 and AVX2+FMA with a run-time choice (`multiversion`).

use crate::spec::NUM_OBJECTS;

// The first layer by hand, for the learner. With W1 split per cell (W1[p, k] the row of cell
// p's embedding component k) and E the embedding table:
//   projections  P[p, o]  = Σ_k E[o, k]·W1[p, k]
//   gradients    dP[p, o] = Σ over rows b holding o in cell p of d[b],
//                dW1[p, k] = Σ_o E[o, k]·dP[p, o],   dE[o, k] = Σ_p ⟨dP[p, o], W1[p, k]⟩.
// Only the pairs (p, o) that some row of the batch holds matter: P elsewhere is never read and
// dP elsewhere is 0. The loops run over blocks of 64 lanes (four independent vector
// accumulators at AVX-512) held in registers, so each value is loaded once per block; with FMA
// the multiply-adds are fused.

const BLOCK: usize = 64;

/// P[p·NUM_OBJECTS + o] = W1_p·E[o] for the pairs `want` marks, or every pair; other rows of
/// `out` are left as they were.
#[allow(unsafe_code)]
#[multiversion::multiversion(targets("x86_64+avx512f+avx512vl", "x86_64+avx2+fma"))]
pub(crate) fn projections_into(
    e: &[f32],
    w1: &[f32],
    want: Option<&[bool]>,
    cells: usize,
    embed: usize,
    h: usize,
    out: &mut [f32],
) {
    let fused = multiversion::target::target_cfg_f!(target_feature = "fma");
    for p in 0..cells {
        let w1p = &w1[p * embed * h..(p + 1) * embed * h];
        for o in 0..NUM_OBJECTS {
            if want.is_some_and(|m| !m[p * NUM_OBJECTS + o]) {
                continue;
            }
            let eo = &e[o * embed..(o + 1) * embed];
            let out = &mut out[(p * NUM_OBJECTS + o) * h..(p * NUM_OBJECTS + o + 1) * h];
            blocks(h, |at, n| {
                let mut acc = [0f32; BLOCK];
                for (k, &ek) in eo.iter().enumerate() {
                    for (a, &w) in acc[..n].iter_mut().zip(&w1p[k * h + at..k * h + at + n]) {
                        *a = madd(fused, ek, w, *a);
                    }
                }
                out[at..at + n].copy_from_slice(&acc[..n]);
            });
        }
    }
}

/// The gradients of `l1.cells` and `embed` from the gradient `d_rows` of the gathered sums of
/// the rows whose gather indices are `idx` (one row of `cells` per row of `d_rows`). `d_w1` is
/// written whole and `d_e` added to. Returns Σ dW1² (for the gradient norm).
#[allow(unsafe_code)]
#[multiversion::multiversion(targets("x86_64+avx512f+avx512vl", "x86_64+avx2+fma"))]
#[allow(clippy::too_many_arguments)]
pub(crate) fn first_layer_grads(
    d_rows: &[f32],
    idx: &[u32],
    e: &[f32],
    w1: &[f32],
    cells: usize,
    embed: usize,
    h: usize,
    d_w1: &mut [f32],
    d_e: &mut [f32],
) -> f64 {
    let fused = multiversion::target::target_cfg_f!(target_feature = "fma");
    let rows = d_rows.len() / h;
    let mut dp = vec![0f32; NUM_OBJECTS * h];
    let mut sq = 0f64;
    // dE's sums stay in lanes until the end (a horizontal sum per (p, o, k) would cost more
    // than the products).
    let mut de_lanes = vec![[0f32; BLOCK]; NUM_OBJECTS * embed];
    let full = h / BLOCK * BLOCK;
    for p in 0..cells {
        // dP[p, ·] for this cell, in a buffer that stays in the L1 cache.
        let mut objs = [0usize; NUM_OBJECTS];
        let mut n_objs = 0;
        let mut seen = [false; NUM_OBJECTS];
        for b in 0..rows {
            let o = idx[b * cells + p] as usize % NUM_OBJECTS;
            let (row, d) = (&mut dp[o * h..(o + 1) * h], &d_rows[b * h..(b + 1) * h]);
            if std::mem::replace(&mut seen[o], true) {
                for (a, &x) in row.iter_mut().zip(d) {
                    *a += x;
                }
            } else {
                row.copy_from_slice(d);
                objs[n_objs] = o;
                n_objs += 1;
            }
        }
        let objs = &objs[..n_objs];
        let w1p = &w1[p * embed * h..(p + 1) * embed * h];
        let mut sq_p = [0f32; BLOCK];
        let mut sq_tail = 0f32;
        for (k, dw) in d_w1[p * embed * h..(p + 1) * embed * h]
            .chunks_exact_mut(h)
            .enumerate()
        {
            for at in (0..full).step_by(BLOCK) {
                let mut acc = [0f32; BLOCK];
                for &o in objs {
                    let ek = e[o * embed + k];
                    for (a, &d) in acc.iter_mut().zip(block(&dp, o * h + at)) {
                        *a = madd(fused, ek, d, *a);
                    }
                }
                for (q, &a) in sq_p.iter_mut().zip(&acc) {
                    *q = madd(fused, a, a, *q);
                }
                dw[at..at + BLOCK].copy_from_slice(&acc);
            }
            for x in full..h {
                let v: f32 = objs.iter().map(|&o| e[o * embed + k] * dp[o * h + x]).sum();
                dw[x] = v;
                sq_tail += v * v;
            }
        }
        sq += (hsum(sq_p) + sq_tail) as f64;
        for &o in objs {
            let d = &dp[o * h..(o + 1) * h];
            for k in 0..embed {
                let w = &w1p[k * h..(k + 1) * h];
                let mut acc = de_lanes[o * embed + k];
                for (wb, db) in w[..full]
                    .chunks_exact(BLOCK)
                    .zip(d[..full].chunks_exact(BLOCK))
                {
                    for ((a, &w), &d) in acc.iter_mut().zip(wb).zip(db) {
                        *a = madd(fused, w, d, *a);
                    }
                }
                de_lanes[o * embed + k] = acc;
                d_e[o * embed + k] += (full..h).map(|x| w[x] * d[x]).sum::<f32>();
            }
        }
    }
    for (de, lanes) in d_e.iter_mut().zip(de_lanes) {
        *de += hsum(lanes);
    }
    sq
}

#[inline(always)]
fn block(x: &[f32], at: usize) -> &[f32; BLOCK] {
    x[at..at + BLOCK].try_into().expect("a block")
}

/// a·b + c, fused into one instruction where the CPU has FMA (`fused` is a constant of each
/// compiled version; without FMA, `mul_add` would be a library call).
#[inline(always)]
fn madd(fused: bool, a: f32, b: f32, c: f32) -> f32 {
    if fused {
        a.mul_add(b, c)
    } else {
        a * b + c
    }
}

/// The sum of a block's lanes by halves (vector adds; a running sum would be 64 dependent ones).
#[inline(always)]
fn hsum(acc: [f32; BLOCK]) -> f32 {
    let mut x = acc;
    let mut n = BLOCK / 2;
    while n > 0 {
        for i in 0..n {
            x[i] += x[i + n];
        }
        n /= 2;
    }
    x[0]
}

/// Calls `f(at, n)` for the blocks of a row of `h`: full blocks of BLOCK, then the rest.
#[inline(always)]
fn blocks(h: usize, mut f: impl FnMut(usize, usize)) {
    let mut at = 0;
    while at + BLOCK <= h {
        f(at, BLOCK);
        at += BLOCK;
    }
    if at < h {
        f(at, h - at);
    }
}

/// out[j] += Σ_m x[j, m]·table[m] over the non-zero x[j, m]: the dense inputs' part of the
/// first layer. They are one-hot codes and flags, a few non-zero per row, so this is a few
/// row additions where a matrix product would multiply mostly zeros.
#[allow(unsafe_code)]
#[multiversion::multiversion(targets("x86_64+avx512f+avx512vl", "x86_64+avx2+fma"))]
pub(crate) fn add_sparse_product(
    x: &[f32],
    width: usize,
    table: &[f32],
    h: usize,
    out: &mut [f32],
) {
    for (xj, o) in x.chunks_exact(width).zip(out.chunks_exact_mut(h)) {
        for (m, &v) in xj.iter().enumerate() {
            if v != 0.0 {
                for (a, &w) in o.iter_mut().zip(&table[m * h..(m + 1) * h]) {
                    *a += v * w;
                }
            }
        }
    }
}

/// grad_table[m] += Σ_j x[j, m]·grad[j]: the backward of [`add_sparse_product`] for its table.
#[allow(unsafe_code)]
#[multiversion::multiversion(targets("x86_64+avx512f+avx512vl", "x86_64+avx2+fma"))]
pub(crate) fn sparse_product_grad(
    x: &[f32],
    width: usize,
    grad: &[f32],
    h: usize,
    grad_table: &mut [f32],
) {
    for (xj, g) in x.chunks_exact(width).zip(grad.chunks_exact(h)) {
        for (m, &v) in xj.iter().enumerate() {
            if v != 0.0 {
                for (a, &d) in grad_table[m * h..(m + 1) * h].iter_mut().zip(g) {
                    *a += v * d;
                }
            }
        }
    }
}

/// dst ← op(a)·op(b), or dst ← dst + op(a)·op(b) with `add`: op(a) is [m, k] and op(b) is
/// [k, n], each given row-major as itself or, with its `…_t` flag, as its transpose ([k, m]
/// and [n, k] row-major); dst is [m, n] row-major. On one thread, through the `gemm` crate's
/// kernels (candle's own): the learner is one process among several on the machine's cores.
#[allow(unsafe_code, clippy::too_many_arguments)]
pub(crate) fn matmul(
    m: usize,
    n: usize,
    k: usize,
    dst: &mut [f32],
    a: &[f32],
    a_t: bool,
    b: &[f32],
    b_t: bool,
    add: bool,
) {
    assert!(
        dst.len() == m * n && a.len() == m * k && b.len() == k * n,
        "matmul: [{m}, {k}]·[{k}, {n}] on buffers of {}, {} and {}",
        a.len(),
        b.len(),
        dst.len()
    );
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !add {
            dst.fill(0.0);
        }
        return;
    }
    // (column stride, row stride) of each operand as stored.
    let (a_cs, a_rs) = if a_t {
        (m as isize, 1)
    } else {
        (1, k as isize)
    };
    let (b_cs, b_rs) = if b_t {
        (k as isize, 1)
    } else {
        (1, n as isize)
    };
    // SAFETY: the three buffers hold the extents the strides reach (asserted above), and dst
    // does not alias a or b (it is borrowed mutably).
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            n as isize,
            add,
            a.as_ptr(),
            a_cs,
            a_rs,
            b.as_ptr(),
            b_cs,
            b_rs,
            1.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}
