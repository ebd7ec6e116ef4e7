/* Shared definitions of the meshparam OpenCL kernels (double precision only).
 *
 * Every kernel here has a NumPy twin of the same name and arguments in
 * meshparam/backends/numpy_backend.py; the twins are the reference and the test oracle.
 *
 * FP_CONTRACT is off so that a*b + c is rounded twice, as NumPy does: the kernels then agree with
 * their twins to a few ulps (often bitwise), which the parity tests check at 1e-12.
 */
#ifndef MESHPARAM_COMMON_H
#define MESHPARAM_COMMON_H

#pragma OPENCL EXTENSION cl_khr_fp64 : enable
#pragma OPENCL FP_CONTRACT OFF

/* Index type of the gather lists (int unless the host builds with -DGATHER_INDEX=long). */
#ifndef GATHER_INDEX
#define GATHER_INDEX int
#endif

/* Written out (not the dot/cross builtins) so that the order of the operations is NumPy's. */
inline double dot3(const double3 a, const double3 b)
{
    return a.x * b.x + a.y * b.y + a.z * b.z;
}

inline double3 cross3(const double3 a, const double3 b)
{
    return (double3)(a.y * b.z - a.z * b.y, a.z * b.x - a.x * b.z, a.x * b.y - a.y * b.x);
}

/* max that propagates NaN, as numpy.max does (fmax would drop it). */
inline double nanmax2(const double a, const double b)
{
    return (isnan(a) || a >= b) ? a : b;
}

/* Row r of an (n, 3) C-contiguous double array. */
inline double3 row3(__global const double *X, const long r)
{
    return vload3(r, X);
}

#endif
