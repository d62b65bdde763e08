// This core's AVX2 multiply-add peak: twelve independent chains of 8-wide FMAs (enough to hide their latency), the
// rate at which a product's inner loop could at best run. Compare a product's GMAC/s in `runtime profile` with it.
// gcc -O2 -mavx2 -mfma -o build/peak runtime/probes/peak.c && build/peak
#include <immintrin.h>
#include <stdio.h>
#include <time.h>
#define F(x) x = _mm256_fmadd_ps(x, m, b);
int main(void) {
  __m256 a0 = _mm256_set1_ps(1), a1 = a0, a2 = a0, a3 = a0, a4 = a0, a5 = a0, a6 = a0, a7 = a0, a8 = a0, a9 = a0,
         a10 = a0, a11 = a0;
  __m256 m = _mm256_set1_ps(0.999999f), b = _mm256_set1_ps(1e-7f);
  for (int round = 0; round < 3; round++) {
    struct timespec t0, t1;
    long n = 400000000 / 12;
    clock_gettime(CLOCK_MONOTONIC, &t0);
    for (long k = 0; k < n; k++) {
      F(a0) F(a1) F(a2) F(a3) F(a4) F(a5) F(a6) F(a7) F(a8) F(a9) F(a10) F(a11)
      // keeps the twelve chains in registers, each step after the last
      __asm__ volatile("" ::"x"(a0), "x"(a1), "x"(a2), "x"(a3), "x"(a4), "x"(a5), "x"(a6), "x"(a7), "x"(a8),
                       "x"(a9), "x"(a10), "x"(a11));
    }
    clock_gettime(CLOCK_MONOTONIC, &t1);
    double s = (t1.tv_sec - t0.tv_sec) + (t1.tv_nsec - t0.tv_nsec) * 1e-9;
    printf("%.2f G FMA instructions/s = %.1f GMAC/s (f32)\n", n * 12 / s / 1e9, n * 12 * 8 / s / 1e9);
  }
  return a0[0] + a11[0] > 1e30;
}
