/* Per-tet kernels: signed volumes, cotangent edge weights (eqs. 4.13, 4.14), stretch edge
 * weights (eq. 4.17) and stretch factors (eq. 4.16).
 *
 * Twins: meshparam.backends.numpy_backend.{tet_volumes, tet_cotangent_edge_weights,
 * tet_stretch_edge_weights, tet_stretch_factors}, equal to the functions of the same names in
 * meshparam.solid.laplacian (the stretch factors to meshparam.solid.bijectivity's sigma).
 * Arrays: V, U (n, 3) double; T (k, 4) long; outputs (k,) or (k, 6) double, C order.
 * Edge order of a (k, 6) row, meshparam.solid.laplacian.TET_EDGES:
 *     (1, 2) (2, 0) (0, 1) (3, 0) (3, 1) (3, 2); column e and column (e + 3) % 6 are opposite.
 */
#include "common.h"

/* Everything meshparam.solid.laplacian._tet_terms computes for one tet: returns 6 * signed volume,
 * writes W_e = -(N_a . N_b) / 36 for the six edges e = (a, b) (N_a the area vector of the face
 * opposite corner a) and the six edge lengths. Written out, not looped over tables of corners:
 * PoCL's code for it is ~20% faster. */
inline double tet_terms(__global const double *X, __global const long *T, const long t,
                        double *W, double *len)
{
    const double3 p0 = row3(X, T[4 * t]);
    const double3 d1 = row3(X, T[4 * t + 1]) - p0;
    const double3 d2 = row3(X, T[4 * t + 2]) - p0;
    const double3 d3 = row3(X, T[4 * t + 3]) - p0;
    /* outward area vectors of a positive tet: faces (0,3,2), (0,1,3), (0,2,1) */
    const double3 N1 = cross3(d3, d2);
    const double3 N2 = cross3(d1, d3);
    const double3 N3 = cross3(d2, d1);
    const double3 N0 = -(N1 + N2 + N3);
    W[0] = -dot3(N1, N2) / 36.0;  /* edge (1, 2) */
    W[1] = -dot3(N2, N0) / 36.0;  /* edge (2, 0) */
    W[2] = -dot3(N0, N1) / 36.0;  /* edge (0, 1) */
    W[3] = -dot3(N3, N0) / 36.0;  /* edge (3, 0) */
    W[4] = -dot3(N3, N1) / 36.0;  /* edge (3, 1) */
    W[5] = -dot3(N3, N2) / 36.0;  /* edge (3, 2) */
    const double3 e0 = d2 - d1, e3 = -d3, e4 = d1 - d3, e5 = d2 - d3;
    len[0] = sqrt(dot3(e0, e0));
    len[1] = sqrt(dot3(d2, d2));  /* |-d2| */
    len[2] = sqrt(dot3(d1, d1));
    len[3] = sqrt(dot3(e3, e3));
    len[4] = sqrt(dot3(e4, e4));
    len[5] = sqrt(dot3(e5, e5));
    return -dot3(d1, N1);
}

inline double signed_volume(__global const double *X, __global const long *T, const long t)
{
    const double3 p0 = row3(X, T[4 * t]);
    const double3 d1 = row3(X, T[4 * t + 1]) - p0;
    const double3 d2 = row3(X, T[4 * t + 2]) - p0;
    const double3 d3 = row3(X, T[4 * t + 3]) - p0;
    return dot3(d1, cross3(d2, d3)) / 6.0;
}

/* meshparam.solid.laplacian._guarded_weights for one tet: s * W / |tau| with
 * s = min(1, clamp / max |cot(image dihedral)|), all six zero when the tet is degenerate or any
 * weight is not finite. NaN propagates through the max and the min as in NumPy. The six edges
 * are spelled out: a loop over (e + 3) % 6 made PoCL's code 2x slower. */
inline void guarded_weights(const double vol6_src, const double vol6_img, const double *W,
                            const double *len, const double clamp, __global double *out)
{
    const double vol_src = fabs(vol6_src) / 6.0;
    const double vol_img = fabs(vol6_img) / 6.0;
    /* |cot theta_cd| |f(tau)| = 6 |W_ab| / |e_cd|, the opposite edge of column e is (e + 3) % 6 */
    double cot_times_vol = 6.0 * fabs(W[0]) / len[3];
    cot_times_vol = nanmax2(cot_times_vol, 6.0 * fabs(W[1]) / len[4]);
    cot_times_vol = nanmax2(cot_times_vol, 6.0 * fabs(W[2]) / len[5]);
    cot_times_vol = nanmax2(cot_times_vol, 6.0 * fabs(W[3]) / len[0]);
    cot_times_vol = nanmax2(cot_times_vol, 6.0 * fabs(W[4]) / len[1]);
    cot_times_vol = nanmax2(cot_times_vol, 6.0 * fabs(W[5]) / len[2]);
    const double x = clamp * vol_img / cot_times_vol;
    const double s = (1.0 <= x) ? 1.0 : x;  /* numpy.minimum(1, x): NaN stays NaN */
    const double r = s / vol_src;
    const double w0 = r * W[0], w1 = r * W[1], w2 = r * W[2];
    const double w3 = r * W[3], w4 = r * W[4], w5 = r * W[5];
    const bool bad = vol_src == 0.0 || vol_img == 0.0
        || !(isfinite(w0) && isfinite(w1) && isfinite(w2) && isfinite(w3) && isfinite(w4) && isfinite(w5));
    out[0] = bad ? 0.0 : w0;
    out[1] = bad ? 0.0 : w1;
    out[2] = bad ? 0.0 : w2;
    out[3] = bad ? 0.0 : w3;
    out[4] = bad ? 0.0 : w4;
    out[5] = bad ? 0.0 : w5;
}

__kernel void tet_volumes(const long k, __global const double *V, __global const long *T,
                          __global double *vol)
{
    const long t = get_global_id(0);
    if (t >= k) return;
    vol[t] = signed_volume(V, T, t);
}

/* W[t, e] = |e_cd| cot(theta_cd) / 6 for edge e = (a, b) with opposite edge (c, d), guarded. */
__kernel void tet_cotangent_edge_weights(const long k, __global const double *V,
                                         __global const long *T, const double clamp,
                                         __global double *W)
{
    const long t = get_global_id(0);
    if (t >= k) return;
    double Wt[6], len[6];
    const double vol6 = tet_terms(V, T, t, Wt, len);
    guarded_weights(vol6, vol6, Wt, len, clamp, W + 6 * t);
}

/* W[t, e] = the image's cotangent weight of edge e divided by sigma = |tau| / |f(tau)|, i.e.
 * -(N_a(f) . N_b(f)) / (36 |tau|), guarded on the image's dihedral cotangents. */
__kernel void tet_stretch_edge_weights(const long k, __global const double *V,
                                       __global const long *T, __global const double *U,
                                       const double clamp, __global double *W)
{
    const long t = get_global_id(0);
    if (t >= k) return;
    double Wt[6], len[6];
    const double vol6_img = tet_terms(U, T, t, Wt, len);
    const double vol6_src = signed_volume(V, T, t) * 6.0;
    guarded_weights(vol6_src, vol6_img, Wt, len, clamp, W + 6 * t);
}

/* sigma[t] = (|tau| / volume) / (|f(tau)| / image_volume) (eq. 4.16 normalised by the total
 * volumes when they are given, raw |tau| / |f(tau)| for 1, 1); inf for a flat image. */
__kernel void tet_stretch_factors(const long k, __global const double *V,
                                  __global const long *T, __global const double *U,
                                  const double volume, const double image_volume,
                                  __global double *sigma)
{
    const long t = get_global_id(0);
    if (t >= k) return;
    const double vs = fabs(signed_volume(V, T, t));
    const double vf = fabs(signed_volume(U, T, t));
    const double s = (vs / volume) / (vf / image_volume);
    sigma[t] = isnan(s) ? INFINITY : s;
}
