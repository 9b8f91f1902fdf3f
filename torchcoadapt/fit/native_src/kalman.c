/* The two-state Kalman filter of torchcoadapt/fit/kalman.py (_filter), with its gradient.
 *
 * The same recursion, in the same order of operations, for S independent rows; each row also
 * carries the derivatives of its states and covariances with respect to its 7 parameters
 * (forward mode: a_f, a_s, b_f, b_s, q_f, q_s, r), so that one pass gives the log-likelihood
 * and its gradient. y, e, m are (N, S) row-major (trial-major); a, b, q are (S, 2); r is (S,).
 * mean and var, (N, S), may be NULL.
 */
#include <math.h>
#include <stdint.h>

#define NP 7

int64_t tca_fit_abi(void) { return 1; }

int tca_fit_kalman2(int64_t S, int64_t N, const double *a, const double *b, const double *q,
                    const double *r, const double *y, const double *e, const double *m, double *ll,
                    double *grad, double *mean, double *var) {
    for (int64_t s = 0; s < S; s++) {
        const double af = a[2 * s], as = a[2 * s + 1], bf = b[2 * s], bs = b[2 * s + 1];
        const double qf = q[2 * s], qs = q[2 * s + 1], rr = r[s];
        const double af2 = af * af, as2 = as * as, afs = af * as;
        double m1 = 0, m2 = 0, p11 = 0, p12 = 0, p22 = 0, acc = 0, count = 0;
        double dm1[NP] = {0}, dm2[NP] = {0}, dp11[NP] = {0}, dp12[NP] = {0}, dp22[NP] = {0};
        double dacc[NP] = {0};
        for (int64_t n = 0; n < N; n++) {
            const double mn = m[n * S + s], en = e[n * S + s], yn = y[n * S + s];
            const double pred = m1 + m2;
            const double v = (yn - pred) * mn;
            const double s1 = p11 + p12, s2 = p12 + p22;
            const double sv = s1 + s2 + rr;
            const double k1 = s1 / sv * mn, k2 = s2 / sv * mn;
            if (mean) mean[n * S + s] = pred;
            if (var) var[n * S + s] = sv;
            acc += mn * (log(sv) + v * v / sv);
            count += mn;
            const double c1 = m1 + k1 * v, c2 = m2 + k2 * v;
            const double d11 = p11 - k1 * s1, d12 = p12 - k1 * s2, d22 = p22 - k2 * s2;
            for (int j = 0; j < NP; j++) {
                const double dv = -(dm1[j] + dm2[j]) * mn;
                const double ds1 = dp11[j] + dp12[j], ds2 = dp12[j] + dp22[j];
                const double dsv = ds1 + ds2 + (j == 6);
                const double dk1 = (ds1 - s1 / sv * dsv) / sv * mn;
                const double dk2 = (ds2 - s2 / sv * dsv) / sv * mn;
                dacc[j] += mn * (dsv / sv + (2 * v * dv - v * v / sv * dsv) / sv);
                const double dc1 = dm1[j] + dk1 * v + k1 * dv, dc2 = dm2[j] + dk2 * v + k2 * dv;
                const double daf = (j == 0), das = (j == 1);
                dm1[j] = daf * c1 + af * dc1 + (j == 2) * en;
                dm2[j] = das * c2 + as * dc2 + (j == 3) * en;
                const double dd11 = dp11[j] - dk1 * s1 - k1 * ds1;
                const double dd12 = dp12[j] - dk1 * s2 - k1 * ds2;
                const double dd22 = dp22[j] - dk2 * s2 - k2 * ds2;
                dp11[j] = 2 * af * daf * d11 + af2 * dd11 + (j == 4);
                dp12[j] = (daf * as + af * das) * d12 + afs * dd12;
                dp22[j] = 2 * as * das * d22 + as2 * dd22 + (j == 5);
            }
            m1 = af * c1 + bf * en;
            m2 = as * c2 + bs * en;
            p11 = af2 * d11 + qf;
            p12 = afs * d12;
            p22 = as2 * d22 + qs;
        }
        ll[s] = -0.5 * (acc + 1.8378770664093453 * count);
        for (int j = 0; j < NP; j++) grad[s * NP + j] = -0.5 * dacc[j];
    }
    return 0;
}
