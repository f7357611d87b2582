/* A/B timing of two builds of the kernel in one process (not a test; `make ab BASE=dir`).
 *
 * `ab N FRAMES lib.so...` loads each library (dlopen, local symbols), gives each its own
 * buffers, and steps them in turns of 16 frames on the same frame, from the environment:
 * SCENE=file: the frame and LUT from a file (`colloc bench tracker --save-scene file` writes
 * the table's scene), else `bench_colloc_pf.c`'s synthetic one; LOST=1: a pair that is not in
 * it, so the targets stay lost; T=k: k targets of that pair, as a unit tracks several (default
 * 1); SIMD=0 or 1: cap the instruction set as colloc_pf_simd does; SEARCH=0: the global
 * search of lost targets off (builds before it ignore the field). The host's slow phases
 * (seconds long on the shared build boxes) then fall on every library alike, which separate
 * runs of two binaries cannot promise. Prints the median and 10th percentile frame time of
 * each, and says so if their particle states differ (they must not).
 */
#define _POSIX_C_SOURCE 199309L
#include <dlfcn.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "colloc_pf.h"
#include "harness.h"

typedef colloc_status (*step_fn)(const colloc_pf_params *, uint32_t, uint32_t, uint32_t,
                                 uint32_t, const colloc_image *, const uint8_t *, float *,
                                 float *, uint32_t *, uint8_t *, double *);
/* the step of builds before the class tables (colour LUT and masks), to compare with them */
typedef colloc_status (*lut_step_fn)(const colloc_pf_params *, uint32_t, uint32_t, uint32_t,
                                     uint32_t, const colloc_image *, const uint16_t *,
                                     const uint16_t *, const uint16_t *, float *, float *,
                                     uint32_t *, uint8_t *, double *);
typedef colloc_status (*init_fn)(const colloc_pf_params *, uint32_t, uint32_t, uint32_t,
                                 uint32_t, uint32_t, float *, uint8_t *);

enum { MAX_LIBS = 8, MAX_TARGETS = 16, TURN = 16, WARM = 2 };

typedef struct {
    step_fn step;         /* or, where NULL, lut_step */
    lut_step_fn lut_step;
    placed_buffers buf;
    uint8_t lost[MAX_TARGETS];
    double det[MAX_TARGETS * COLLOC_DET_FIELDS], *dt;
    uint32_t frame;
    int done;
} lib_run;

/* A SCENE_W x SCENE_H BGR frame, then COLLOC_LUT_SIZE uint16 LUT entries (host byte order). */
static int scene_load(const char *path, uint8_t *img, uint16_t *lut)
{
    FILE *f = fopen(path, "rb");
    const size_t px = (size_t)SCENE_W * SCENE_H * 3;
    const int ok = f != NULL && fread(img, 1, px, f) == px
                   && fread(lut, sizeof *lut, COLLOC_LUT_SIZE, f) == COLLOC_LUT_SIZE;
    if (!ok) {
        fprintf(stderr, "%s: not a %dx%d frame and a LUT\n", path, SCENE_W, SCENE_H);
    }
    if (f != NULL) {
        fclose(f);
    }
    return ok;
}

typedef struct {
    const colloc_pf_params *prm;
    uint32_t t, n;
    const colloc_image *im;
    const uint16_t *lut, *top, *bottom;
    const uint8_t *classes;
} scene_args;

static void step_once(lib_run *r, const scene_args *a)
{
    if (r->step != NULL) {
        r->step(a->prm, 1, r->frame, a->t, a->n, a->im, a->classes, r->buf.state,
                r->buf.scratch, r->buf.work, r->lost, r->det);
    } else {
        r->lut_step(a->prm, 1, r->frame, a->t, a->n, a->im, a->lut, a->top, a->bottom,
                    r->buf.state, r->buf.scratch, r->buf.work, r->lost, r->det);
    }
}

int main(int argc, char **argv)
{
    if (argc < 4 || argc - 3 > MAX_LIBS) {
        fprintf(stderr, "usage: %s N FRAMES lib.so... (at most %d libraries)\n", argv[0],
                MAX_LIBS);
        return 2;
    }
    const uint32_t n = (uint32_t)atoi(argv[1]);
    const int frames = atoi(argv[2]), libs = argc - 3;
    const uint32_t w = SCENE_W, h = SCENE_H;
    uint8_t *img = malloc((size_t)w * h * 3);
    uint16_t *lut = calloc(COLLOC_LUT_SIZE, sizeof *lut);
    scene_fill(img, lut, 1);
    if (getenv("SCENE") != NULL && !scene_load(getenv("SCENE"), img, lut)) {
        return 1;
    }
    const int lost_pair = getenv("LOST") != NULL;
    const uint32_t t = getenv("T") != NULL ? (uint32_t)atoi(getenv("T")) : 1;
    if (t < 1 || t > MAX_TARGETS) {
        fprintf(stderr, "T must be 1..%d\n", MAX_TARGETS);
        return 2;
    }
    uint16_t top[MAX_TARGETS], bottom[MAX_TARGETS];
    for (uint32_t k = 0; k < t; ++k) {
        top[k] = lost_pair ? 4 : 1;
        bottom[k] = lost_pair ? 8 : 2;
    }
    colloc_pf_params prm = harness_params(n);
    if (getenv("SEARCH") != NULL && atoi(getenv("SEARCH")) == 0) {
        prm.search_fraction = 0.0f;
    }
    const colloc_image im = {img, w, h, (size_t)w * 3};
    uint8_t *classes = malloc((size_t)t * COLLOC_CLASS_BYTES);
    const scene_args args = {&prm, t, n, &im, lut, top, bottom, classes};
    lib_run run[MAX_LIBS];
    for (int l = 0; l < libs; ++l) {
        void *so = dlopen(argv[3 + l], RTLD_NOW | RTLD_LOCAL);
        if (so == NULL) {
            fprintf(stderr, "%s\n", dlerror());
            return 1;
        }
        lib_run *r = &run[l];
        /* ISO C has no object-to-function pointer cast; POSIX guarantees the bytes match */
        void *sym_step = dlsym(so, "colloc_pf_step"), *sym_init = dlsym(so, "colloc_pf_init");
        void *sym_simd = dlsym(so, "colloc_pf_simd");
        void *sym_classes = dlsym(so, "colloc_pf_classes");
        init_fn init;
        int (*simd)(int);
        r->step = NULL;
        r->lut_step = NULL;
        if (sym_classes != NULL) {
            colloc_status (*build)(const uint16_t *, uint32_t, const uint16_t *,
                                   const uint16_t *, uint8_t *);
            memcpy(&build, &sym_classes, sizeof build);
            build(lut, t, top, bottom, classes);
            memcpy(&r->step, &sym_step, sizeof r->step);
        } else {
            memcpy(&r->lut_step, &sym_step, sizeof r->lut_step);
        }
        memcpy(&init, &sym_init, sizeof init);
        memcpy(&simd, &sym_simd, sizeof simd);
        if (sym_step == NULL || sym_init == NULL || sym_simd == NULL) {
            fprintf(stderr, "%s: no colloc_pf_step/init/simd\n", argv[3 + l]);
            return 1;
        }
        if (getenv("SIMD") != NULL) {
            simd(atoi(getenv("SIMD")));
        }
        r->buf = placed_alloc(t, n);
        r->dt = malloc(sizeof(double) * (size_t)frames);
        r->frame = 0;
        r->done = 0;
        init(&prm, 1, t, n, w, h, r->buf.state, r->lost);
        for (; r->frame < 20; ++r->frame) {
            step_once(r, &args);
        }
    }
    /* turns of TURN timed frames; the first WARM after a switch refill the caches, untimed */
    while (run[libs - 1].done < frames) {
        for (int l = 0; l < libs; ++l) {
            lib_run *r = &run[l];
            for (int k = 0; k < WARM + TURN && r->done < frames; ++k, ++r->frame) {
                const double t0 = now_s();
                step_once(r, &args);
                const double dt = now_s() - t0;
                if (k >= WARM) {
                    r->dt[r->done++] = dt;
                }
            }
        }
    }
    printf("T=%u x N=%u %s, %d frames each, SIMD cap %s, ns/particle/frame:\n", t, n,
           lost_pair ? "targets lost" : "landmark present", frames,
           getenv("SIMD") != NULL ? getenv("SIMD") : "none");
    const double particles = (double)n * t;
    for (int l = 0; l < libs; ++l) {
        lib_run *r = &run[l];
        const int same = memcmp(r->buf.state, run[0].buf.state, sizeof(float) * 5 * n * t) == 0;
        qsort(r->dt, (size_t)frames, sizeof(double), by_value);
        printf("  %-40s median %7.3f  p10 %7.3f%s\n", argv[3 + l],
               r->dt[frames / 2] / particles * 1e9, r->dt[frames / 10] / particles * 1e9,
               same ? "" : "  STATE DIFFERS from the first");
    }
    for (int l = 0; l < libs; ++l) {
        free(run[l].dt);
        free(run[l].buf.arena);
    }
    free(img);
    free(lut);
    free(classes);
    return 0;
}
