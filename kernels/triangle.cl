/* Per-triangle kernels: areas, cotangent weights (eq. 4.2) and stretch weights (eq. 4.9).
 *
 * Twins: meshparam.backends.numpy_backend.{face_areas, face_cotangent_weights,
 * face_stretch_weights}, equal to meshparam.geometry.face_areas,
 * meshparam.surface.laplacian.cotangent_corner_weights and meshparam.surface.laplacian.stretch_corner_weights.
 * Arrays: V, U (n, 3) double; F (m, 3) long; outputs (m,) or (m, 3) double, C order.
 */
#include "common.h"

/* Twice the area, |(p1 - p0) x (p2 - p0)|. */
inline double double_area(const double3 p0, const double3 p1, const double3 p2)
{
    const double3 c = cross3(p1 - p0, p2 - p0);
    return sqrt(dot3(c, c));
}

/* Cotangent at each corner, guarded as meshparam.surface.laplacian.cotangents: a face with a non-finite
 * cotangent (zero area) gets zeros; a face whose largest |cot| exceeds clamp has all three scaled
 * by clamp / max (one factor keeps the element matrix PSD). Corner k: a = p[k+1] - p[k],
 * b = p[k+2] - p[k], cot = a.b / |a0 x b0|. Written out (no loop over an array of points):
 * PoCL's code for the loop was 3x slower. */
inline double3 guarded_cotangents(const double3 p0, const double3 p1, const double3 p2,
                                  const double clamp)
{
    const double crn = double_area(p0, p1, p2);
    double3 cot = (double3)(dot3(p1 - p0, p2 - p0) / crn,
                            dot3(p2 - p1, p0 - p1) / crn,
                            dot3(p0 - p2, p1 - p2) / crn);
    if (!(isfinite(cot.x) && isfinite(cot.y) && isfinite(cot.z))) {
        cot = (double3)(0.0, 0.0, 0.0);
    }
    const double big = fmax(fabs(cot.x), fmax(fabs(cot.y), fabs(cot.z)));
    const double scale = big > clamp ? clamp / fmax(big, 1e-300) : 1.0;
    return cot * scale;
}

inline void store3(__global double *W, const long f, const double3 w)
{
    W[3 * f] = w.x;
    W[3 * f + 1] = w.y;
    W[3 * f + 2] = w.z;
}

__kernel void face_areas(const long m, __global const double *V, __global const long *F,
                         __global double *A)
{
    const long f = get_global_id(0);
    if (f >= m) return;
    const double3 p0 = row3(V, F[3 * f]), p1 = row3(V, F[3 * f + 1]), p2 = row3(V, F[3 * f + 2]);
    A[f] = 0.5 * double_area(p0, p1, p2);
}

/* W[f, k] = cot(angle at F[f, k]) / 2, the weight of the opposite edge (F[f, k+1], F[f, k+2]). */
__kernel void face_cotangent_weights(const long m, __global const double *V,
                                     __global const long *F, const double clamp,
                                     __global double *W)
{
    const long f = get_global_id(0);
    if (f >= m) return;
    const double3 cot = guarded_cotangents(row3(V, F[3 * f]), row3(V, F[3 * f + 1]),
                                           row3(V, F[3 * f + 2]), clamp);
    store3(W, f, 0.5 * cot);
}

/* W[f, k] = cot_k(f(t)) / 2 / sigma(t), sigma = |t| / max(|f(t)|, 1e-300): the image's cotangent
 * weights scaled by |f(t)| / |t|. A zero-area source face divides by zero, as the library does. */
__kernel void face_stretch_weights(const long m, __global const double *V,
                                   __global const long *F, __global const double *U,
                                   const double clamp, __global double *W)
{
    const long f = get_global_id(0);
    if (f >= m) return;
    const long i0 = F[3 * f], i1 = F[3 * f + 1], i2 = F[3 * f + 2];
    const double3 q0 = row3(U, i0), q1 = row3(U, i1), q2 = row3(U, i2);
    const double area = 0.5 * double_area(row3(V, i0), row3(V, i1), row3(V, i2));
    const double image_area = 0.5 * double_area(q0, q1, q2);
    const double sigma = area / fmax(image_area, 1e-300);
    store3(W, f, 0.5 * guarded_cotangents(q0, q1, q2, clamp) / sigma);
}
