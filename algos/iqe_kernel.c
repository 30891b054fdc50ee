/* Interval-union length for the IQE head on CPU (algos/iqe_native.py builds and loads this file).

   Per row: starts l_j = x_j, ends r_j = max(x_j, y_j), j < D.
     length = |U_j [l_j, r_j]| = sum over the starts in sorted order of (M_j - max(l_(j), M_(j-1))),
   M_j the running maximum of the ends (the same closed form and the same exactly non-negative terms as the
   torch implementation in algos/qrl.py, `_IntervalUnionLength`).
   The gradient is piecewise constant: a start that opens a piece gets -1, the end attaining the running maximum
   where a piece closes gets +1 (it belongs to y if y > x, else to x). The forward pass writes these coefficients
   (int8) so that the backward pass is a multiply-add. The sort is Batcher's odd-even merge network over
   (order-preserving bits of the start, index) keys: branch-free, unlike an insertion sort (2.3x slower here).

   x: [R, D] starts shared by G partners y: [G, R, D]. Rows [r0, r1) only, so callers can split rows over threads. */
#include <stdint.h>
#include <string.h>

#define IQE_MAX_DIM 256

int iqe_max_dim(void) { return IQE_MAX_DIM; }

/* float -> uint32 with the same order (negative floats reversed below the positive ones) */
static inline uint32_t sortable_bits(float v)
{
    uint32_t u;
    memcpy(&u, &v, sizeof u);
    return u ^ ((uint32_t)(-(int32_t)(u >> 31)) | 0x80000000u);
}

/* Batcher's odd-even merge sort network for d keys: the network on n = next power of two, minus the comparators
   that touch a key >= d (an implicit +inf padding that would never move). Data-independent, so the sort has no
   unpredictable branches. */
#define IQE_MAX_COMPARATORS 4096 /* the network for n = 256 has 3,839 */
static int batcher_network(int d, uint8_t *lo, uint8_t *hi)
{
    int n = 1, count = 0;
    while (n < d) n <<= 1;
    for (int p = 1; p < n; p <<= 1)
        for (int k = p; k >= 1; k >>= 1)
            for (int j = k % p; j + k < n; j += 2 * k)
                for (int i = 0; i < k && i + j + k < n; ++i)
                    if ((i + j) / (2 * p) == (i + j + k) / (2 * p) && i + j + k < d) {
                        lo[count] = (uint8_t)(i + j);
                        hi[count] = (uint8_t)(i + j + k);
                        ++count;
                    }
    return count;
}

void iqe_forward(const float *x, const float *y, float *out, int8_t *coef_x, int8_t *coef_y,
                 int64_t G, int64_t R, int64_t D, int64_t r0, int64_t r1)
{
    float starts[IQE_MAX_DIM];
    int order[IQE_MAX_DIM];
    uint64_t keys[IQE_MAX_DIM];
    uint8_t lo[IQE_MAX_COMPARATORS], hi[IQE_MAX_COMPARATORS];
    const int n_comparators = batcher_network((int)D, lo, hi);
    for (int64_t row = r0; row < r1; ++row) {
        const float *xr = x + row * D;
        /* sort once for all G partners: keys (order-preserving bits of the start, index) through the network */
        for (int j = 0; j < D; ++j) keys[j] = ((uint64_t)sortable_bits(xr[j]) << 32) | (uint64_t)j;
        for (int c = 0; c < n_comparators; ++c) {
            const uint64_t a = keys[lo[c]], b = keys[hi[c]];
            keys[lo[c]] = a < b ? a : b;
            keys[hi[c]] = a < b ? b : a;
        }
        for (int j = 0; j < D; ++j) {
            order[j] = (int)(keys[j] & 0xFFFFFFFFu);
            starts[j] = xr[order[j]];
        }
        for (int64_t g = 0; g < G; ++g) {
            const int64_t base = (g * R + row) * D;
            const float *yr = y + base;
            int8_t *cx = coef_x + base, *cy = coef_y + base;
            memset(cx, 0, (size_t)D);
            memset(cy, 0, (size_t)D);
            int i = order[0];
            float running_max = yr[i] > starts[0] ? yr[i] : starts[0];
            int closer = i;
            float length = running_max - starts[0];
            cx[i] -= 1;
            for (int j = 1; j < D; ++j) {
                i = order[j];
                const float l = starts[j];
                const float r = yr[i] > l ? yr[i] : l;
                if (l > running_max) { /* a gap: the piece ending at running_max closes, a new one opens */
                    if (yr[closer] > xr[closer]) cy[closer] += 1; else cx[closer] += 1;
                    cx[i] -= 1;
                    length += r - l;
                    running_max = r;
                    closer = i;
                } else if (r > running_max) {
                    length += r - running_max;
                    running_max = r;
                    closer = i;
                }
            }
            if (yr[closer] > xr[closer]) cy[closer] += 1; else cx[closer] += 1;
            out[g * R + row] = length;
        }
    }
}

/* grad_x[r, d] = sum_g grad_out[g, r] * coef_x[g, r, d];  grad_y[g, r, d] = grad_out[g, r] * coef_y[g, r, d] */
void iqe_backward(const float *grad_out, const int8_t *coef_x, const int8_t *coef_y, float *grad_x, float *grad_y,
                  int64_t G, int64_t R, int64_t D, int64_t r0, int64_t r1)
{
    for (int64_t row = r0; row < r1; ++row) {
        float *gx = grad_x + row * D;
        for (int64_t d = 0; d < D; ++d) gx[d] = 0.0f;
        for (int64_t g = 0; g < G; ++g) {
            const int64_t base = (g * R + row) * D;
            const float go = grad_out[g * R + row];
            const int8_t *cx = coef_x + base, *cy = coef_y + base;
            float *gy = grad_y + base;
            for (int64_t d = 0; d < D; ++d) {
                gx[d] += go * (float)cx[d];
                gy[d] = go * (float)cy[d];
            }
        }
    }
}
