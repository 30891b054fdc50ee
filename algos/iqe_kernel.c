/* Interval-union length for the IQE head on CPU (algos/iqe_native.py builds and loads this file).

   Per row: starts l_j = x_j, ends r_j = max(x_j, y_j), j < D.
     length = |U_j [l_j, r_j]| = sum over the starts in sorted order of (M_j - max(l_(j), M_(j-1))),
   M_j the running maximum of the ends (the same closed form and the same exactly non-negative terms as the
   torch implementation in algos/qrl.py, `_IntervalUnionLength`).
   The gradient is piecewise constant: a start that opens a piece gets -1, the end attaining the running maximum
   where a piece closes gets +1 (it belongs to y if y > x, else to x). The forward pass writes these coefficients
   (int8) so that the backward pass is a multiply-add.

   x: [R, D] starts shared by G partners y: [G, R, D]. Rows [r0, r1) only, so callers can split rows over threads. */
#include <stdint.h>
#include <string.h>

#define IQE_MAX_DIM 256

int iqe_max_dim(void) { return IQE_MAX_DIM; }

void iqe_forward(const float *x, const float *y, float *out, int8_t *coef_x, int8_t *coef_y,
                 int64_t G, int64_t R, int64_t D, int64_t r0, int64_t r1)
{
    float starts[IQE_MAX_DIM];
    int order[IQE_MAX_DIM];
    for (int64_t row = r0; row < r1; ++row) {
        const float *xr = x + row * D;
        /* insertion sort: D is small (8-64), and the sort is done once for all G partners */
        for (int j = 0; j < D; ++j) {
            float v = xr[j];
            int k = j;
            while (k > 0 && starts[k - 1] > v) {
                starts[k] = starts[k - 1];
                order[k] = order[k - 1];
                --k;
            }
            starts[k] = v;
            order[k] = j;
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
