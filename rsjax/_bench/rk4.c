/* rsjax's own C baseline for `rsjax bench` (its c-yardstick row): the standard case written by
 * hand, as a measure of what this machine does with plain compiled loops.
 *
 * The closed loop (1) under the tracking law (13)-(14) and the regulator (16)-(17) (the controls
 * are off once |x^| < eps, so a trajectory that has entered the ball stays where it is), the
 * paper's reference (5)-(8), classic RK4 at the fixed step H for STEPS steps, float64. Every
 * trajectory takes every step (frozen once inside): the work is N * STEPS trajectory-steps, as
 * rsjax bench counts it. The hitting time is the first grid point k * H with |x^| < eps (so it is
 * quantised to the step), -1 where there is none.
 *
 * Layout: the lanes in blocks of BLOCK, each block's state in five arrays of its own (one per
 * coordinate) so that the inner loop over a block's lanes is one SIMD loop; the reference is
 * evaluated once per step and block (it does not depend on the lane); the blocks are shared out
 * over OpenMP threads where the compiler has OpenMP (rsjax/_bench/_peers.py builds this file).
 *
 *   rk4 ICS HITS N H STEPS K_U K_V M T EPS
 *
 * ICS: N x 5 float64 (row-major), read; HITS: N float64, written. Prints one JSON line:
 * {"seconds": ..., "threads": ..., "nonfinite": ...}: the integration's seconds alone, and how many
 * trajectories end with a non-finite state (no stiffness handling here: large gains blow up). */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
#ifdef _OPENMP
#include <omp.h>
#endif

#define BLOCK 256
#define PI 3.14159265358979323846

typedef struct {
  double u, v, x, y; /* u_r, v_r, x_r, y_r */
} Ref;

typedef struct {
  double x, y, z1, z2, z3;
} State;

typedef struct {
  double k_u, k_v, M, T, eps;
} Case;

/* (5)-(8): u_r = M sin(4 pi t / T) on the first half of each period, v_r on the second; x_r, y_r
 * their integrals from the start of the half period, M T (1 - cos(4 pi t / T)) / (4 pi). */
static Ref reference(double t, const Case *c) {
  double s = t / c->T - floor(t / c->T);
  double th = 4.0 * PI * s;
  double pulse = c->M * sin(th), integral = c->M * c->T * (1.0 - cos(th)) / (4.0 * PI);
  Ref r = {0.0, 0.0, 0.0, 0.0};
  if (s < 0.5) {
    r.u = pulse;
    r.x = integral;
  } else {
    r.v = pulse;
    r.y = integral;
  }
  return r;
}

/* (1): x' = u, y' = v, z1' = x v, z2' = x^2 v, z3' = x y v, with u, v from (13)-(14), whose
 * bracket is z1 + x z2 + y z3. */
static inline State field(State s, Ref r, double k_u, double k_v) {
  double bracket = s.z1 + s.x * s.z2 + s.y * s.z3;
  double u = r.u - r.v * bracket - k_u * (s.x - r.x);
  double v = r.v - k_v * (s.y - r.y + s.x * bracket);
  double xv = s.x * v;
  State d = {u, v, xv, s.x * xv, s.y * xv};
  return d;
}

static inline State along(State s, double h, State d) {
  State o = {s.x + h * d.x, s.y + h * d.y, s.z1 + h * d.z1, s.z2 + h * d.z2, s.z3 + h * d.z3};
  return o;
}

/* One block of lanes [first, first + n) over every step; returns how many end non-finite. */
static long run_block(const double *ics, double *hits, long first, int n, double h, long steps,
                      const Case *c) {
  double x[BLOCK], y[BLOCK], z1[BLOCK], z2[BLOCK], z3[BLOCK], hit[BLOCK];
  double eps2 = c->eps * c->eps;
  for (int i = 0; i < n; i++) {
    const double *row = ics + 5 * (first + i);
    x[i] = row[0], y[i] = row[1], z1[i] = row[2], z2[i] = row[3], z3[i] = row[4];
    hit[i] = -1.0;
  }
  for (long k = 0; k < steps; k++) {
    double t = (double)k * h;
    Ref r0 = reference(t, c), r1 = reference(t + 0.5 * h, c), r2 = reference(t + h, c);
#pragma omp simd
    for (int i = 0; i < n; i++) {
      State s = {x[i], y[i], z1[i], z2[i], z3[i]};
      double norm2 = s.x * s.x + s.y * s.y + s.z1 * s.z1 + s.z2 * s.z2 + s.z3 * s.z3;
      if (hit[i] < 0.0 && norm2 < eps2) hit[i] = t;
      double w = hit[i] < 0.0 ? h / 6.0 : 0.0; /* inside the ball: the controls are off */
      State a = field(s, r0, c->k_u, c->k_v);
      State b = field(along(s, 0.5 * h, a), r1, c->k_u, c->k_v);
      State d = field(along(s, 0.5 * h, b), r1, c->k_u, c->k_v);
      State e = field(along(s, h, d), r2, c->k_u, c->k_v);
      x[i] = s.x + w * (a.x + 2.0 * (b.x + d.x) + e.x);
      y[i] = s.y + w * (a.y + 2.0 * (b.y + d.y) + e.y);
      z1[i] = s.z1 + w * (a.z1 + 2.0 * (b.z1 + d.z1) + e.z1);
      z2[i] = s.z2 + w * (a.z2 + 2.0 * (b.z2 + d.z2) + e.z2);
      z3[i] = s.z3 + w * (a.z3 + 2.0 * (b.z3 + d.z3) + e.z3);
    }
  }
  long nonfinite = 0;
  for (int i = 0; i < n; i++) {
    hits[first + i] = hit[i];
    nonfinite += !isfinite(x[i] + y[i] + z1[i] + z2[i] + z3[i]);
  }
  return nonfinite;
}

static double now(void) {
  struct timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

static int fail(const char *what) {
  fprintf(stderr, "rk4: %s\n", what);
  return 1;
}

int main(int argc, char **argv) {
  if (argc != 11) return fail("usage: rk4 ICS HITS N H STEPS K_U K_V M T EPS");
  long n = atol(argv[3]), steps = atol(argv[5]);
  double h = atof(argv[4]);
  Case c = {atof(argv[6]), atof(argv[7]), atof(argv[8]), atof(argv[9]), atof(argv[10])};
  if (n <= 0 || steps <= 0 || !(h > 0.0)) return fail("N, H and STEPS must be positive");
  double *ics = malloc(sizeof(double) * 5 * (size_t)n), *hits = malloc(sizeof(double) * (size_t)n);
  if (!ics || !hits) return fail("out of memory");
  FILE *f = fopen(argv[1], "rb");
  if (!f || fread(ics, sizeof(double), 5 * (size_t)n, f) != 5 * (size_t)n) return fail("cannot read ICS");
  fclose(f);
  long blocks = (n + BLOCK - 1) / BLOCK;
  int threads = 1;
  long nonfinite = 0;
  double t0 = now();
#pragma omp parallel for schedule(dynamic, 1) reduction(+ : nonfinite)
  for (long b = 0; b < blocks; b++) {
    long first = b * BLOCK;
    nonfinite += run_block(ics, hits, first, (int)(n - first < BLOCK ? n - first : BLOCK), h, steps, &c);
  }
  double seconds = now() - t0;
#ifdef _OPENMP
  threads = omp_get_max_threads();
#endif
  f = fopen(argv[2], "wb");
  if (!f || fwrite(hits, sizeof(double), (size_t)n, f) != (size_t)n) return fail("cannot write HITS");
  fclose(f);
  printf("{\"seconds\": %.9g, \"threads\": %d, \"nonfinite\": %ld}\n", seconds, threads, nonfinite);
  free(ics);
  free(hits);
  return 0;
}
