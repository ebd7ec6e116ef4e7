/* Accumulation of element values into a fixed sparse pattern, without float atomics.
 *
 * Twin: meshparam.backends.numpy_backend.gather_signed_sums. The host builds the gather list once
 * per pattern (meshparam.backends.gather): target i sums the entries offsets[i] .. offsets[i+1] - 1
 * of sources, in the order of the library's np.bincount, each naming one element value, a negative
 * entry s standing for -values[~s]. One work-item per target, so no two work-items write the
 * same place.
 */
#include "common.h"

__kernel void gather_signed_sums(const long n, __global const GATHER_INDEX *offsets,
                                 __global const GATHER_INDEX *sources,
                                 __global const double *values, __global double *sums)
{
    const long i = get_global_id(0);
    if (i >= n) return;
    double s = 0.0;
    const GATHER_INDEX end = offsets[i + 1];
    for (GATHER_INDEX j = offsets[i]; j < end; ++j) {
        const GATHER_INDEX src = sources[j];
        s += src >= 0 ? values[src] : -values[~src];
    }
    sums[i] = s;
}
