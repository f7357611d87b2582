/* The global search of a lost target: docs/tracker-kernel.md, "Search" (colloc/tracker/search.py
 * is the same in NumPy).
 *
 * A grid of step S over the whole frame is classified with the target's class table; a grid
 * point with the top colour whose lower neighbour has the bottom colour is a candidate. The
 * scan reads one pixel per grid point (the lower one only where the upper has the top colour,
 * which few pixels do), so it costs about (W / S) * (H / S) table reads per lost target and
 * frame, whatever N. Candidates are packed (j << 18 | i << 4 | h), h the band-height estimate.
 */
#include "colloc_search.h"

#include <stddef.h>
#include <stdint.h>

#include "colloc_pixel.h"
#include "colloc_rng.h"

enum { RUN_CAP = 8 };

static inline uint32_t grid_count(uint32_t side, uint32_t step)
{
    const uint32_t off = step / 2;
    return side > off ? (side - off + step - 1) / step : 0;
}

/* class bits of grid point (i, j) */
static inline uint32_t grid_class(const colloc_image *img, const uint8_t *cls, uint32_t step,
                                  uint32_t i, uint32_t j)
{
    const uint32_t off = step / 2;
    const uint8_t *px = img->pixels + (size_t)(off + j * step) * img->row_stride
                        + 3 * (size_t)(off + i * step);
    return cls[lut_index(px)];
}

/* h = min(top run up from row j, bottom run down from row j + 1), each at most RUN_CAP */
static uint32_t band_rows(const colloc_image *img, const uint8_t *cls, uint32_t step,
                          uint32_t ny, uint32_t i, uint32_t j)
{
    uint32_t up = 0, down = 0;
    while (up < RUN_CAP && up <= j && (grid_class(img, cls, step, i, j - up) & 1)) {
        ++up;
    }
    while (down < RUN_CAP && j + 1 + down < ny && (grid_class(img, cls, step, i, j + 1 + down) & 2)) {
        ++down;
    }
    return up < down ? up : down;
}

uint32_t colloc_search(const colloc_pf_params *p, uint32_t fkey, uint32_t g0, uint32_t n,
                       const colloc_image *img, const uint8_t *cls, uint32_t *cand, float *st)
{
    const uint32_t step = p->search_step_px;
    /* K = floor(search_fraction * N), the product in double (as the NumPy reference) */
    const uint32_t k_seeds = (uint32_t)((double)p->search_fraction * (double)n);
    if (k_seeds == 0 || step == 0) {
        return 0;
    }
    const uint32_t nx = grid_count(img->width, step), ny = grid_count(img->height, step);
    if (ny < 2 || nx == 0 || nx > COLLOC_SEARCH_MAX_SIDE || ny > COLLOC_SEARCH_MAX_SIDE) {
        return 0;
    }
    const uint32_t off = step / 2, cap = 2 * n;
    const size_t down = (size_t)step * img->row_stride;
    uint32_t m = 0;
    for (uint32_t j = 0; j + 1 < ny && m < cap; ++j) {
        const uint8_t *row = img->pixels + (size_t)(off + j * step) * img->row_stride + 3 * off;
        for (uint32_t i = 0; i < nx; ++i) {
            const uint8_t *px = row + 3 * (size_t)i * step;
            if ((cls[lut_index(px)] & 1) && (cls[lut_index(px + down)] & 2)) {
                cand[m++] = j << 18 | i << 4 | band_rows(img, cls, step, ny, i, j);
                if (m == cap) {
                    break;
                }
            }
        }
    }
    if (m == 0) {
        return 0;
    }
    float *x = st, *y = st + n, *vx = st + 2 * (size_t)n, *vy = st + 3 * (size_t)n;
    float *s = st + 4 * (size_t)n;
    const float fs = (float)step, s_min = p->scale_min_px, s_max = p->scale_max_px;
    const float x_max = (float)(img->width - 1), y_max = (float)(img->height - 1);
    uint32_t r = 0; /* i mod m, counted (no division per seed) */
    for (uint32_t i = 0; i < k_seeds; ++i) {
        const uint32_t pick = m >= k_seeds ? (uint32_t)((uint64_t)i * m / k_seeds) : r;
        r = r + 1 == m ? 0 : r + 1;
        const uint32_t c = cand[pick], h = c & 15U, gi = (c >> 4) & 0x3fffU, gj = c >> 18;
        const uint32_t key = colloc_particle_key(fkey, g0 + i);
        const float u9 = colloc_uniform(colloc_draw(key, 9));
        const float u10 = colloc_uniform(colloc_draw(key, 10));
        const float u11 = colloc_uniform(colloc_draw(key, 11));
        float px = (float)(gi * step + off) + (u9 - 0.5f) * fs;
        float py = (float)(gj * step + off) + u10 * fs;
        float s_hi = (float)((h + 1) * step) / 0.75f;
        s_hi = s_hi < s_max ? s_hi : s_max;
        float d = s_hi - s_min;
        d = d > 0.0f ? d : 0.0f;
        px = px > 0.0f ? px : 0.0f;
        px = px < x_max ? px : x_max;
        py = py > 0.0f ? py : 0.0f;
        py = py < y_max ? py : y_max;
        x[i] = px;
        y[i] = py;
        vx[i] = 0.0f;
        vy[i] = 0.0f;
        s[i] = s_min + u11 * d;
    }
    return k_seeds;
}
