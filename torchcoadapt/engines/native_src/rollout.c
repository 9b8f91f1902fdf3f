/* The native engine (train.engine=native): the fused rollout as a C kernel, loaded by
 * torchcoadapt/engines/native.py through ctypes. Built on first use with the machine's C compiler; a
 * machine without one runs the eager engine instead. kernel.h holds the loop, once per dtype;
 * person.h the person's-clock loop (each pair's trials in turn, its human learning between them). */

#include <stdint.h>
#ifdef _OPENMP
#include <omp.h>
#endif

#define TCA_TWO_PI 6.283185307179586
#ifndef WF64
#define WF64 16
#endif
#ifndef WF32
#define WF32 32
#endif

/* log, sin, cos from the C library; with TCA_VECTOR_MATH their SIMD variants (glibc's libmvec)
 * are declared so that the lane loops vectorise. sqrt is the correctly rounded instruction. */
#ifdef TCA_VECTOR_MATH
#define TCA_SIMD _Pragma("omp declare simd notinbranch")
#else
#define TCA_SIMD
#endif
TCA_SIMD extern double log(double);
TCA_SIMD extern double sin(double);
TCA_SIMD extern double cos(double);
TCA_SIMD extern float logf(float);
TCA_SIMD extern float sinf(float);
TCA_SIMD extern float cosf(float);
extern double atan2(double, double);
extern float atan2f(float, float);

/* The 32-bit hash of noise.py (hash32). */
static inline uint32_t h32(uint32_t x) {
    x ^= x >> 16;
    x *= 0x21f0aaadu;
    x ^= x >> 15;
    x *= 0x735a2d97u;
    return x ^ (x >> 15);
}

int tca_abi_version(void) { return 8; }

/* Trials per chunk a thread takes at a time (tca_rollout_all_*). */
#define CHUNK 2048

/* The most parameter elements D whose G(PO)MDP sums the kernel keeps (the linear policy's 4). */
#define DMAX 4
int tca_max_params(void) { return DMAX; }

/* 1 when built with OpenMP: tca_rollout_all_* then runs its threads itself. */
int tca_openmp(void) {
#ifdef _OPENMP
    return 1;
#else
    return 0;
#endif
}

/* Indices into out (NOUT, B). */
enum { O_RET, O_REWARD, O_PATH, O_SEE_X, O_SEE_Y, O_SEX_XX, O_SEX_XY, O_SEX_YX,
       O_SEX_YY, O_SXX_XX, O_SXX_XY, O_SXX_YX, O_SXX_YY, O_A0X, O_A0Y, O_D0, O_DIST, NOUT_ };
int tca_outputs(void) { return NOUT_; }

/* Indices into a pair's row of hum (P, HUM_) in tca_person_* (person.h): parameters, then state. */
enum { H_AF, H_BF, H_AS, H_BS, H_CLIP, H_PLAN, H_EXEC, H_SIGNAL, H_SIGMA, H_LR, H_DECAY, H_RATE,
       H_XF, H_XS, H_PHI, H_BASE, H_SEEN, HUM_ };
int tca_human_fields(void) { return HUM_; }


#define REAL double
#define W WF64 /* lanes: trials stepped together */
#define SUFFIX f64
#define LOG log
#define SIN sin
#define COS cos
#define SQRT __builtin_sqrt
#define ATAN2 atan2
#include "kernel.h"
#include "person.h"
#undef REAL
#undef W
#undef SUFFIX
#undef LOG
#undef SIN
#undef COS
#undef SQRT
#undef ATAN2

#define REAL float
#define W WF32
#define SUFFIX f32
#define LOG logf
#define SIN sinf
#define COS cosf
#define SQRT __builtin_sqrtf
#define ATAN2 atan2f
#include "kernel.h"
#include "person.h"
