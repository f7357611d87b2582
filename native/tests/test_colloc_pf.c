/* C tests of the colloc particle-filter kernel (no Python): `make -C native test|asan|aarch64`. */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "colloc_pf.h"
#include "colloc_weigh.h" /* internal: the class map is compared with the direct tests */

static int failures = 0;

#define CHECK(cond)                                                                    \
    do {                                                                               \
        if (!(cond)) {                                                                 \
            fprintf(stderr, "%s:%d: CHECK failed: %s\n", __FILE__, __LINE__, #cond);  \
            ++failures;                                                                \
        }                                                                              \
    } while (0)

enum { W = 160, H = 120, N = 2048 };

static colloc_pf_params default_params(void)
{
    colloc_pf_params p = {2.0f, 12.0f, 1.0f, 0.8f, 0.05f, 3.0f, 40.0f, 0.1f, 10.0f, 0.02f, 256, 1,
                          0.0f, 4};
    return p;
}

typedef struct {
    uint8_t *img;
    uint16_t *lut;
    uint8_t *classes; /* of two targets: green over red, red over green */
    float *state, *scratch;
    uint32_t *cum;
    uint8_t lost[2];
    double det[2 * COLLOC_DET_FIELDS];
} fixture;

static uint32_t lut_index(uint8_t b, uint8_t g, uint8_t r)
{
    return ((uint32_t)(b >> 3) << 10) | ((uint32_t)(g >> 3) << 5) | (uint32_t)(r >> 3);
}

/* The fixture's class tables from its LUT (again after the LUT changes). */
static void fixture_classes(fixture *f)
{
    static const uint16_t top[2] = {1, 2}, bottom[2] = {2, 1};
    CHECK(colloc_pf_classes(f->lut, 2, top, bottom, f->classes) == COLLOC_OK);
}

/* Noise background with a green-over-red block whose colour transition is at (80, 60). */
static fixture make_fixture(int with_target)
{
    fixture f;
    f.img = malloc((size_t)W * H * 3);
    f.lut = calloc(COLLOC_LUT_SIZE, sizeof *f.lut);
    f.state = malloc(sizeof(float) * 2 * 5 * N);
    f.scratch = malloc(sizeof(float) * 5 * N);
    f.cum = malloc(sizeof(uint32_t) * (2 * N + 1));
    uint32_t h = 12345u;
    for (size_t i = 0; i < (size_t)W * H * 3; ++i) {
        h = h * 1664525u + 1013904223u;
        f.img[i] = (uint8_t)(h >> 24);
    }
    if (with_target) {
        for (int y = 30; y < 90; ++y) {
            for (int x = 70; x < 90; ++x) {
                uint8_t *p = f.img + ((size_t)y * W + (size_t)x) * 3;
                p[0] = 0;
                p[1] = y < 60 ? 250 : 0;
                p[2] = y < 60 ? 0 : 250;
            }
        }
    }
    f.lut[lut_index(0, 250, 0)] = 1; /* green */
    f.lut[lut_index(0, 0, 250)] = 2; /* red */
    f.classes = malloc(2 * (size_t)COLLOC_CLASS_BYTES);
    fixture_classes(&f);
    return f;
}

static void free_fixture(fixture *f)
{
    free(f->img);
    free(f->lut);
    free(f->classes);
    free(f->state);
    free(f->scratch);
    free(f->cum);
}

/* One frame of t targets x n <= N particles. */
static colloc_status step_n(fixture *f, const colloc_pf_params *p, uint32_t frame, uint32_t t,
                            uint32_t n)
{
    const colloc_image im = {f->img, W, H, (size_t)W * 3};
    return colloc_pf_step(p, 7, frame, t, n, &im, f->classes, f->state, f->scratch, f->cum,
                          f->lost, f->det);
}

static colloc_status step(fixture *f, const colloc_pf_params *p, uint32_t frame, uint32_t t)
{
    return step_n(f, p, frame, t, N);
}

static void test_status(void)
{
    fixture f = make_fixture(1);
    colloc_pf_params p = default_params();
    uint32_t out[4];
    CHECK(colloc_rng_fill(1, 2, 3, 4, 0, NULL) == COLLOC_ERR_NULL);
    CHECK(colloc_rng_fill(1, 2, 3, 4, 0, out) == COLLOC_OK);
    CHECK(colloc_pf_init(NULL, 0, 1, N, W, H, f.state, f.lost) == COLLOC_ERR_NULL);
    CHECK(colloc_pf_init(&p, 0, 0, N, W, H, f.state, f.lost) == COLLOC_ERR_SIZE);
    CHECK(colloc_pf_init(&p, 0, 1, 0, W, H, f.state, f.lost) == COLLOC_ERR_SIZE);
    CHECK(colloc_pf_init(&p, 0, 1, N, 0, H, f.state, f.lost) == COLLOC_ERR_SIZE);
    CHECK(colloc_pf_init(&p, 0, 1, N, W, H, f.state, f.lost) == COLLOC_OK);
    colloc_pf_params bad = p;
    bad.scale_min_px = 50.0f; /* above scale_max_px */
    CHECK(colloc_pf_check_params(&bad, N) == COLLOC_ERR_PARAM);
    bad = p;
    bad.sigma_pos_px = NAN;
    CHECK(colloc_pf_check_params(&bad, N) == COLLOC_ERR_PARAM);
    bad = p;
    bad.weight_hi = 1u << 21; /* N * W_HI >= 2^31 */
    CHECK(colloc_pf_check_params(&bad, N) == COLLOC_ERR_PARAM);
    bad = p;
    bad.weight_lo = 0;
    CHECK(step(&f, &bad, 0, 1) == COLLOC_ERR_PARAM);
    const colloc_image narrow = {f.img, W, H, (size_t)W * 3 - 1};
    CHECK(colloc_pf_step(&p, 7, 0, 1, N, &narrow, f.classes, f.state, f.scratch, f.cum, f.lost,
                         f.det) == COLLOC_ERR_SIZE);
    CHECK(colloc_pf_step(&p, 7, 0, 1, N, &narrow, NULL, f.state, f.scratch, f.cum, f.lost,
                         f.det) == COLLOC_ERR_NULL);
    const uint16_t m = 1;
    CHECK(colloc_pf_classes(NULL, 1, &m, &m, f.classes) == COLLOC_ERR_NULL);
    CHECK(colloc_pf_classes(f.lut, 1, &m, NULL, f.classes) == COLLOC_ERR_NULL);
    CHECK(colloc_pf_classes(f.lut, 0, &m, &m, f.classes) == COLLOC_ERR_SIZE);
    free_fixture(&f);
}

/* Each target's table: bit 0 where the LUT entry meets its top mask, bit 1 its bottom mask,
 * every entry (the last included), then zero padding. */
static void test_class_tables(void)
{
    uint16_t *lut = malloc(sizeof(uint16_t) * COLLOC_LUT_SIZE);
    uint8_t *cls = malloc(3 * (size_t)COLLOC_CLASS_BYTES);
    uint32_t h = 99u;
    for (uint32_t i = 0; i < COLLOC_LUT_SIZE; ++i) {
        h = h * 1664525u + 1013904223u;
        lut[i] = (uint16_t)(h >> 16);
    }
    memset(cls, 0xee, 3 * (size_t)COLLOC_CLASS_BYTES);
    const uint16_t top[3] = {1, 0x0300, 0x8000}, bottom[3] = {2, 0x0006, 0x0001};
    CHECK(colloc_pf_classes(lut, 3, top, bottom, cls) == COLLOC_OK);
    int wrong = 0;
    for (uint32_t t = 0; t < 3; ++t) {
        const uint8_t *c = cls + (size_t)t * COLLOC_CLASS_BYTES;
        for (uint32_t i = 0; i < COLLOC_LUT_SIZE; ++i) {
            wrong += c[i] != (((lut[i] & top[t]) != 0) | ((lut[i] & bottom[t]) != 0) << 1);
        }
        for (uint32_t i = COLLOC_LUT_SIZE; i < COLLOC_CLASS_BYTES; ++i) {
            wrong += c[i] != 0;
        }
    }
    CHECK(wrong == 0);
    free(lut);
    free(cls);
}

static void test_init_ranges(void)
{
    fixture f = make_fixture(1);
    colloc_pf_params p = default_params();
    CHECK(colloc_pf_init(&p, 3, 2, N, W, H, f.state, f.lost) == COLLOC_OK);
    int ok = 1;
    for (int t = 0; t < 2; ++t) {
        const float *x = f.state + (size_t)t * 5 * N, *y = x + N, *vx = y + N, *s = x + 4 * N;
        for (int i = 0; i < N; ++i) {
            ok &= x[i] >= 0.0f && x[i] < W && y[i] >= 0.0f && y[i] < H && vx[i] == 0.0f;
            ok &= s[i] >= p.scale_min_px && s[i] <= p.scale_max_px;
        }
        CHECK(f.lost[t] == 1);
    }
    CHECK(ok);
    free_fixture(&f);
}

/* No noise, no reseeding and no colour anywhere: every weight is equal, so predict and the
 * systematic resampling are both the identity and the state must come back bit for bit. */
static void test_identity_on_equal_weights(void)
{
    fixture f = make_fixture(0);
    memset(f.lut, 0, sizeof(uint16_t) * COLLOC_LUT_SIZE);
    fixture_classes(&f);
    colloc_pf_params p = default_params();
    p.sigma_pos_px = p.sigma_pos_lost_px = p.sigma_vel_px = p.sigma_scale_rel = 0.0f;
    p.reseed_fraction = 0.0f;
    CHECK(colloc_pf_init(&p, 5, 2, N, W, H, f.state, f.lost) == COLLOC_OK);
    /* the first step clamps x > W - 1 and y > H - 1 from init; from then on nothing moves */
    CHECK(step(&f, &p, 0, 2) == COLLOC_OK);
    float *before = malloc(sizeof(float) * 2 * 5 * N);
    memcpy(before, f.state, sizeof(float) * 2 * 5 * N);
    for (uint32_t frame = 1; frame < 4; ++frame) {
        CHECK(step(&f, &p, frame, 2) == COLLOC_OK);
    }
    CHECK(memcmp(before, f.state, sizeof(float) * 2 * 5 * N) == 0);
    CHECK(f.det[4] == 0.0 && f.det[5] == 0.0); /* no hits, not detected */
    free(before);
    free_fixture(&f);
}

/* The filter finds the green-over-red transition and, for the swapped pair, finds nothing. */
static void test_tracks_transition(void)
{
    fixture f = make_fixture(1);
    colloc_pf_params p = default_params();
    CHECK(colloc_pf_init(&p, 9, 2, N, W, H, f.state, f.lost) == COLLOC_OK);
    for (uint32_t frame = 0; frame < 30; ++frame) {
        CHECK(step(&f, &p, frame, 2) == COLLOC_OK);
    }
    const double *d = f.det;
    CHECK(d[5] == 1.0);
    CHECK(fabs(d[0] - 80.0) < 3.0 && fabs(d[1] - 60.0) < 3.0);
    CHECK(d[2] >= 0.0 && d[2] <= p.spread_threshold_px);
    CHECK(d[3] >= p.scale_min_px && d[3] <= p.scale_max_px);
    CHECK(d[4] > 0.05 && d[4] <= 1.0);
    CHECK(f.lost[0] == 0);
    const double *d1 = f.det + COLLOC_DET_FIELDS; /* red over green: absent */
    CHECK(d1[5] == 0.0 && f.lost[1] == 1);
    free_fixture(&f);
}

/* The global search of a lost target: seeds in the block's grid cells, none without a
 * transition, and the landmark found in a few frames from a uniform start. */
static void test_search(void)
{
    fixture f = make_fixture(1), empty = make_fixture(0);
    colloc_pf_params p = default_params();
    p.search_fraction = 0.25f;
    const colloc_image im = {f.img, W, H, (size_t)W * 3}, im0 = {empty.img, W, H, (size_t)W * 3};
    uint32_t seeded = 99;
    for (size_t i = 0; i < 5 * (size_t)N; ++i) {
        f.scratch[i] = -1.0f;
    }
    CHECK(colloc_pf_search(&p, 7, 2, 0, N, &im, f.classes, f.cum, f.scratch, &seeded)
          == COLLOC_OK);
    CHECK(seeded == N / 4);
    int inside = 1;
    for (uint32_t i = 0; i < seeded; ++i) {
        /* grid columns 70..86 and row 58 (green) over 62 (red) see the block */
        inside &= f.scratch[i] >= 68.0f && f.scratch[i] < 88.0f;
        inside &= f.scratch[N + i] >= 58.0f && f.scratch[N + i] < 62.0f;
        inside &= f.scratch[2 * N + i] == 0.0f && f.scratch[3 * N + i] == 0.0f;
        inside &= f.scratch[4 * N + i] >= p.scale_min_px && f.scratch[4 * N + i] <= p.scale_max_px;
    }
    CHECK(inside);
    CHECK(f.scratch[seeded] == -1.0f && f.scratch[4 * N + seeded] == -1.0f); /* only [0, K) */
    /* the transition is between grid rows 14 and 15: odd frames scan the other row pairs */
    CHECK(colloc_pf_search(&p, 7, 3, 0, N, &im, f.classes, f.cum, f.scratch, &seeded)
          == COLLOC_OK);
    CHECK(seeded == 0);
    CHECK(colloc_pf_search(&p, 7, 2, 0, N, &im0, empty.classes, f.cum, f.scratch, &seeded)
          == COLLOC_OK);
    CHECK(seeded == 0);
    CHECK(colloc_pf_search(&p, 7, 2, 0, N, &im, f.classes, NULL, f.scratch, &seeded)
          == COLLOC_ERR_NULL);
    colloc_pf_params bad = p;
    bad.search_step_px = 0;
    CHECK(colloc_pf_search(&bad, 7, 2, 0, N, &im, f.classes, f.cum, f.scratch, &seeded)
          == COLLOC_ERR_PARAM);
    bad.search_fraction = 0.0f; /* off: the step does not matter, nothing is written */
    CHECK(colloc_pf_search(&bad, 7, 2, 0, N, &im, f.classes, f.cum, f.scratch, &seeded)
          == COLLOC_OK);
    CHECK(seeded == 0);
    /* a uniform start finds the block within 4 frames (test_tracks_transition allows 30) */
    CHECK(colloc_pf_init(&p, 9, 2, N, W, H, f.state, f.lost) == COLLOC_OK);
    f.det[5] = 0.0;
    for (uint32_t frame = 0; frame < 4 && f.det[5] != 1.0; ++frame) {
        CHECK(step(&f, &p, frame, 2) == COLLOC_OK);
    }
    CHECK(f.det[5] == 1.0 && fabs(f.det[0] - 80.0) < 3.0 && fabs(f.det[1] - 60.0) < 3.0);
    free_fixture(&f);
    free_fixture(&empty);
}

/* Every SIMD level (AVX2, AVX-512F) gives the portable loop's states and detections, bit for
 * bit, with N a multiple of the vector widths and not (the tails of every loop run). */
static void test_simd_matches_scalar(void)
{
    colloc_pf_params p = default_params();
    const int had = colloc_pf_simd(-1);
    const int best = colloc_pf_simd(2);
    const uint32_t counts[2] = {N, N - 3};
    for (int c = 0; c < 2; ++c) {
        const uint32_t n = counts[c];
        fixture ref = make_fixture(1);
        CHECK(colloc_pf_init(&p, 11, 2, n, W, H, ref.state, ref.lost) == COLLOC_OK);
        colloc_pf_simd(0);
        for (uint32_t frame = 0; frame < 12; ++frame) {
            CHECK(step_n(&ref, &p, frame, 2, n) == COLLOC_OK);
        }
        for (int level = 1; level <= best; ++level) {
            fixture f = make_fixture(1);
            CHECK(colloc_pf_init(&p, 11, 2, n, W, H, f.state, f.lost) == COLLOC_OK);
            CHECK(colloc_pf_simd(level) == level);
            for (uint32_t frame = 0; frame < 12; ++frame) {
                CHECK(step_n(&f, &p, frame, 2, n) == COLLOC_OK);
            }
            CHECK(memcmp(f.state, ref.state, sizeof(float) * 2 * 5 * n) == 0);
            CHECK(memcmp(f.det, ref.det, sizeof f.det) == 0);
            free_fixture(&f);
        }
        free_fixture(&ref);
    }
    colloc_pf_simd(had);
    printf("simd levels compared with the portable loop: %d (%s)\n", best,
           best == 2 ? "AVX2, AVX-512F" : best == 1 ? "AVX2" : "none available");
}

/* The class map gives the direct tests' hits exactly, at every SIMD level: random pixels (few
 * colours, or the full range with white pixels: the LUT's last entry) and colour masks,
 * particles packed near each corner and the centre (test pixels off the image on two sides,
 * the box at the image's last byte), scales small and large, and the fallback when the box
 * does not fit. */
static void test_classmap_matches_direct(void)
{
    enum { M = 1003 }; /* not a multiple of the vector width: the tails run too */
    uint8_t *img = malloc((size_t)W * H * 3);
    uint16_t *lut = malloc(sizeof(uint16_t) * COLLOC_LUT_SIZE);
    uint8_t *cls = malloc(COLLOC_CLASS_BYTES);
    float *x = malloc(sizeof(float) * M), *y = malloc(sizeof(float) * M);
    float *s = malloc(sizeof(float) * M);
    uint32_t *direct = malloc(sizeof(uint32_t) * M), *mapped = malloc(sizeof(uint32_t) * M);
    uint8_t *buf = malloc((size_t)W * H + 3);
    uint32_t h = 777u;
#define NEXT() (h = h * 1664525u + 1013904223u, h >> 8)
    for (uint32_t i = 0; i < COLLOC_LUT_SIZE; ++i) {
        lut[i] = (uint16_t)(NEXT() % 8 ? 3 : NEXT() & 0x7); /* both bits, mostly: many hits */
    }
    const uint16_t top = 1, bottom = 2;
    CHECK(colloc_pf_classes(lut, 1, &top, &bottom, cls) == COLLOC_OK);
    const colloc_image im = {img, W, H, (size_t)W * 3};
    const float cx[5] = {1.0f, W - 2.0f, 1.0f, W - 2.0f, W / 2.0f};
    const float cy[5] = {1.0f, 1.0f, H - 2.0f, H - 2.0f, H / 2.0f};
    const int best = colloc_pf_simd(-1);
    int compared = 0, some_hits = 0;
    for (int c = 0; c < 10; ++c) {
        if (c % 5 == 0) {
            for (size_t i = 0; i < (size_t)W * H * 3; ++i) {
                /* few distinct colours (tests pass often), then the full range */
                img[i] = (uint8_t)(c == 0 ? NEXT() & 0x60 : NEXT() & 0xff);
            }
            for (size_t i = 0; c != 0 && i < (size_t)W * H; i += 7) {
                memset(img + 3 * i, 255, 3);
            }
        }
        for (int big = 0; big < 2; ++big) {
            for (uint32_t i = 0; i < M; ++i) {
                x[i] = cx[c % 5] + (float)(NEXT() % 2000) * 0.004f - 4.0f;
                y[i] = cy[c % 5] + (float)(NEXT() % 2000) * 0.004f - 4.0f;
                x[i] = x[i] < 0.0f ? 0.0f : x[i] > W - 1.0f ? W - 1.0f : x[i];
                y[i] = y[i] < 0.0f ? 0.0f : y[i] > H - 1.0f ? H - 1.0f : y[i];
                s[i] = 3.0f + (float)(NEXT() % 1000) * (big ? 0.05f : 0.005f);
            }
            for (int level = 0; level <= best; ++level) {
                /* too small (direct), sometimes enough, always enough (these boxes, unclipped, are
                 * smaller than the image) */
                const size_t caps[3] = {8, 300, (size_t)W * H + 3};
                for (int k = 0; k < 3; ++k) {
                    const size_t cap = caps[k];
                    const uint32_t hd = colloc_weigh(&im, cls, M, x, y, s, direct, level, NULL,
                                                     0);
                    const uint32_t hm = colloc_weigh(&im, cls, M, x, y, s, mapped, level, buf,
                                                     cap);
                    CHECK(hd == hm);
                    CHECK(memcmp(direct, mapped, sizeof(uint32_t) * M) == 0);
                    some_hits += hd > 0;
                    ++compared;
                }
            }
        }
    }
    CHECK(some_hits > compared / 2);
    printf("class map vs direct tests: %d comparisons, %d with hits\n", compared, some_hits);
#undef NEXT
    free(img);
    free(lut);
    free(cls);
    free(x);
    free(y);
    free(s);
    free(direct);
    free(mapped);
    free(buf);
}

/* The filter's states are the same with the class map on and off. */
static void test_classmap_step_parity(void)
{
    colloc_pf_params p = default_params();
    fixture a = make_fixture(1), b = make_fixture(1);
    CHECK(colloc_pf_init(&p, 13, 2, N, W, H, a.state, a.lost) == COLLOC_OK);
    CHECK(colloc_pf_init(&p, 13, 2, N, W, H, b.state, b.lost) == COLLOC_OK);
    const int had = colloc_pf_classmap(-1);
    for (uint32_t frame = 0; frame < 20; ++frame) {
        CHECK(colloc_pf_classmap(0) == 0);
        CHECK(step(&a, &p, frame, 2) == COLLOC_OK);
        CHECK(colloc_pf_classmap(1) == 1);
        CHECK(step(&b, &p, frame, 2) == COLLOC_OK);
        CHECK(memcmp(a.state, b.state, sizeof(float) * 2 * 5 * N) == 0);
        CHECK(memcmp(a.det, b.det, sizeof a.det) == 0);
    }
    CHECK(a.lost[0] == 0); /* tracked: the map was in use */
    colloc_pf_classmap(had);
    free_fixture(&a);
    free_fixture(&b);
}

/* Same seed, same result; another seed, another result. */
static void test_determinism(void)
{
    fixture a = make_fixture(1), b = make_fixture(1);
    colloc_pf_params p = default_params();
    colloc_pf_init(&p, 1, 1, N, W, H, a.state, a.lost);
    colloc_pf_init(&p, 1, 1, N, W, H, b.state, b.lost);
    step(&a, &p, 0, 1);
    step(&b, &p, 0, 1);
    CHECK(memcmp(a.state, b.state, sizeof(float) * 5 * N) == 0);
    colloc_pf_init(&p, 2, 1, N, W, H, b.state, b.lost);
    step(&b, &p, 0, 1);
    CHECK(memcmp(a.state, b.state, sizeof(float) * 5 * N) != 0);
    free_fixture(&a);
    free_fixture(&b);
}

int main(void)
{
    test_status();
    test_class_tables();
    test_init_ranges();
    test_identity_on_equal_weights();
    test_tracks_transition();
    test_search();
    test_simd_matches_scalar();
    test_classmap_matches_direct();
    test_classmap_step_parity();
    test_determinism();
    if (failures) {
        fprintf(stderr, "%d check(s) failed\n", failures);
        return 1;
    }
    printf("colloc_pf C tests: all passed\n");
    return 0;
}
