/* One dtype of the person's-clock rollout: included by rollout.c after kernel.h, with the same
 * REAL, SUFFIX, LOG, COS, SIN, SQRT and ATAN2 set.
 *
 * Each pair p of [p_begin, p_end) plays its N trials one after another, and its human learns after
 * every trial (train.timeline=person; torchcoadapt/engines/timeline.py). Per step of trial k, with
 * d = target - pos (the generic loop's NoisyHuman.forward and RotationPolicy.sample):
 *
 *     aim = c + s_p eta + xi_k + s_e eps_t      the human's aim offset (eta, xi: counter 0 of the
 *                                               human's seeds; eps_t, zeta_t: counter t + 1)
 *     u = v_max (1 + k_s zeta_t) R(-aim) d/|d|  the human's command (the ideal human: aim 0, k_s 0)
 *     x = R(gamma_bias) u,  a = M0 x + sigma e_t,  pos' = clamp(pos + s dt),  r as in kernel.h
 *
 * where the screen motion s is the action a itself, or under an error clamp (prm[13] != 0,
 * ReachTask.shown) |a| d/|d|: straight at the target at the action's speed, whatever the command,
 * so that the human sees no error. The scores are the action's (a), clamped or not.
 *
 * and after the trial, from its first screen motion s_0 (e = -angle(a_0, target - start),
 * clipped) or its return R:
 *
 *     adaptive (kind 1):  x_f <- A_f x_f + B_f e,  x_s <- A_s x_s + B_s e,  c = x_f + x_s
 *     pg (kind 2):        b = seen ? b : R,  phi <- (1 - decay) phi + lr xi/sigma^2 (R - b),
 *                         b <- b + beta (R - b),  c = phi
 *
 * A trial that starts inside its target takes no step and teaches nothing. The per-trial sums,
 * the step table for G(PO)MDP (one learner's rows per pair) and the recorded paths are those of
 * tca_rollout_ (kernel.h), for the flat trial index i = p N + k. hum (P, HUM_) holds each pair's
 * human: its parameters and its state, updated in place; comp (B,), when not NULL, receives each
 * trial's c as the trial met it (before its learning), radians.
 */

/* The N(0, 1) pair of counter t of seeds (sa, sb): noise.py's gaussian. */
static inline void CAT(pair_noise, SUFFIX)(uint32_t sa, uint32_t sb, uint32_t t, REAL *ex, REAL *ey) {
    uint32_t c0 = h32(2u * t + 1u), c1 = h32(2u * t + 2u);
    uint32_t b0 = h32(sb ^ h32(sa ^ c0)), b1 = h32(sb ^ h32(sa ^ c1));
    REAL u1 = (REAL)(int32_t)((b0 >> 9) * 2u + 1u) * (REAL)0x1p-24;
    REAL u2 = (REAL)(int32_t)(b1 >> 8) * (REAL)0x1p-24;
    REAL radius = SQRT((REAL)-2.0 * LOG(u1));
    REAL angle = (REAL)TCA_TWO_PI * u2;
    *ex = radius * COS(angle);
    *ey = radius * SIN(angle);
}

int CAT(tca_person_, SUFFIX)(int64_t P, int64_t N, int64_t p_begin, int64_t p_end,
                             const REAL *restrict pos0, const REAL *restrict target,
                             const int64_t *restrict seeds, const int64_t *restrict hseeds,
                             const REAL *restrict M0, const REAL *restrict prm, int64_t max_steps,
                             int64_t kind, int64_t noise, REAL *restrict hum, REAL *restrict out,
                             int64_t *restrict steps_out, int64_t D, const REAL *restrict coef,
                             REAL *restrict step_out, int64_t record, REAL *restrict paths,
                             REAL *restrict comp) {
    /* prm: as tca_rollout_, then the clamp flag; noise: bits 1 planning, 2 execution, 4 speed, 8 exploration */
    if (D < 0 || D > DMAX || kind < 0 || kind > 2) return 2;
    const int64_t B = P * N, S = 1 + 6 * D;
    const REAL t00 = prm[0], t01 = prm[1], t10 = prm[2], t11 = prm[3], s0 = prm[4], s1 = prm[5];
    const REAL v_max = prm[6], dt = prm[7], lo = prm[8], hi = prm[9], rad = prm[10], gamma = prm[11];
    const REAL tiny = prm[12];
    const int clamp = prm[13] != 0;
    for (int64_t p = p_begin; p < p_end; p++) {
        REAL *h = hum + p * HUM_;
        const REAL m0 = M0[4 * p], m1 = M0[4 * p + 1], m2 = M0[4 * p + 2], m3 = M0[4 * p + 3];
        REAL kq[4 * DMAX];
        for (int64_t q = 0; q < 4 * D; q++) kq[q] = coef[p * D * 4 + q];
        for (int64_t k = 0; k < N; k++) {
            int64_t i = p * N + k;
            REAL x0 = pos0[2 * i], y0 = pos0[2 * i + 1], gx = target[2 * i], gy = target[2 * i + 1];
            REAL wx = gx - x0, wy = gy - y0;
            REAL d0 = SQRT(wx * wx + wy * wy);
            if (comp) comp[i] = kind == 1 ? h[H_XF] + h[H_XS] : (kind == 2 ? h[H_PHI] : 0);
            if (d0 <= rad || max_steps <= 0) { /* no step, nothing learned */
                for (int q = 0; q < NOUT_; q++) out[q * B + i] = 0;
                out[O_D0 * B + i] = d0;
                out[O_DIST * B + i] = d0;
                steps_out[i] = 0;
                if (i < record) { /* it stays where it started */
                    REAL *row = paths + i * (max_steps + 1) * 2;
                    row[0] = x0; row[1] = y0;
                    CAT(hold_path, SUFFIX)(row, 0, max_steps);
                }
                continue;
            }
            uint32_t sa = (uint32_t)seeds[i], sb = (uint32_t)seeds[B + i];
            uint32_t ha = noise ? (uint32_t)hseeds[i] : 0u, hb = noise ? (uint32_t)hseeds[B + i] : 0u;
            REAL c = kind == 1 ? h[H_XF] + h[H_XS] : (kind == 2 ? h[H_PHI] : 0);
            REAL plan = c, xi = 0;
            if (noise & 9) {
                REAL eta, z;
                CAT(pair_noise, SUFFIX)(ha, hb, 0u, &eta, &z);
                if (noise & 1) plan = plan + h[H_PLAN] * eta;
                if (noise & 8) { xi = h[H_SIGMA] * z; plan = plan + xi; }
            }
            REAL px = x0, py = y0, disc = 1, ret = 0, rsum = 0, path = 0, a0x = 0, a0y = 0;
            REAL see_x = 0, see_y = 0, sex_xx = 0, sex_xy = 0, sex_yx = 0, sex_yy = 0;
            REAL sxx_xx = 0, sxx_xy = 0, sxx_yy = 0, dl = d0;
            REAL cs[DMAX];
            for (int64_t hh = 0; hh < D; hh++) cs[hh] = 0;
            if (i < record) { paths[i * (max_steps + 1) * 2] = x0; paths[i * (max_steps + 1) * 2 + 1] = y0; }
            int64_t t = 0;
            for (;;) {
                REAL aim = plan, speed = v_max;
                if (noise & 6) {
                    REAL eps, zeta;
                    CAT(pair_noise, SUFFIX)(ha, hb, (uint32_t)t + 1u, &eps, &zeta);
                    if (noise & 2) aim = aim + h[H_EXEC] * eps;
                    if (noise & 4) speed = speed * (1 + h[H_SIGNAL] * zeta);
                }
                REAL qx = gx - px, qy = gy - py;
                REAL nrm = SQRT(qx * qx + qy * qy);
                nrm = nrm > tiny ? nrm : tiny;
                REAL dx = qx / nrm, dy = qy / nrm;
                REAL ca = COS(aim), sn = SIN(aim);
                REAL ux = speed * (ca * dx - sn * dy), uy = speed * (sn * dx + ca * dy);
                REAL xx = t00 * ux + t01 * uy, xy = t10 * ux + t11 * uy;
                REAL ex, ey;
                CAT(pair_noise, SUFFIX)(sa, sb, (uint32_t)t, &ex, &ey);
                REAL e_x = s0 * ex, e_y = s1 * ey;
                REAL ax = (m0 * xx + m1 * xy) + e_x, ay = (m2 * xx + m3 * xy) + e_y;
                if (clamp) { /* the screen goes straight at the target at the action's speed */
                    REAL sp = SQRT(ax * ax + ay * ay);
                    ax = sp * dx; ay = sp * dy;
                }
                REAL nx = px + ax * dt, ny = py + ay * dt;
                nx = nx < lo ? lo : nx; nx = nx > hi ? hi : nx;
                ny = ny < lo ? lo : ny; ny = ny > hi ? hi : ny;
                REAL fx = gx - nx, fy = gy - ny, vx = nx - px, vy = ny - py;
                REAL dn = SQRT(fx * fx + fy * fy), tr = SQRT(vx * vx + vy * vy);
                REAL r = (dl - dn) / (tr > tiny ? tr : tiny);
                r = r < -1 ? -1 : r; r = r > 1 ? 1 : r;
                r = tr > 0 ? r : 0;
                REAL rho = disc * r;
                if (t == 0) { a0x = ax; a0y = ay; }
                for (int64_t hh = 0; hh < D; hh++)
                    cs[hh] += kq[4 * hh] * e_x * xx + kq[4 * hh + 1] * e_x * xy + kq[4 * hh + 2] * e_y * xx +
                              kq[4 * hh + 3] * e_y * xy;
                ret += rho; rsum += r; path += tr; disc *= gamma;
                see_x += e_x * e_x; see_y += e_y * e_y;
                sex_xx += e_x * xx; sex_xy += e_x * xy; sex_yx += e_y * xx; sex_yy += e_y * xy;
                sxx_xx += xx * xx; sxx_xy += xx * xy; sxx_yy += xy * xy;
                px = nx; py = ny; dl = dn;
                if (D > 0) {
                    REAL *row = step_out + (p * max_steps + t) * S;
                    row[0] += rho;
                    for (int64_t hh = 0; hh < D; hh++) {
                        REAL ch = cs[hh], c2 = ch * ch;
                        row[1 + hh] += ch * rho;
                        row[1 + D + hh] += c2 * rho;
                        row[1 + 2 * D + hh] += c2;
                        row[1 + 3 * D + hh] += ch;
                    }
                }
                t++;
                if (i < record) {
                    REAL *at = paths + (i * (max_steps + 1) + t) * 2;
                    at[0] = px; at[1] = py;
                }
                if (!(dn > rad) || t >= max_steps) break;
            }
            if (i < record) CAT(hold_path, SUFFIX)(paths + i * (max_steps + 1) * 2, t, max_steps);
            REAL v[NOUT_] = {ret, rsum, path, see_x, see_y, sex_xx, sex_xy, sex_yx, sex_yy,
                             sxx_xx, sxx_xy, sxx_xy, sxx_yy, a0x, a0y, d0, dl};
            for (int q = 0; q < NOUT_; q++) out[q * B + i] = v[q];
            steps_out[i] = t;
            if (D > 0 && t < max_steps) { /* the steps after its end: its last c counts */
                REAL *row = step_out + (p * max_steps + t) * S;
                for (int64_t hh = 0; hh < D; hh++) {
                    row[1 + 4 * D + hh] += cs[hh] * cs[hh];
                    row[1 + 5 * D + hh] += cs[hh];
                }
            }
            /* the human learns from this trial (model.human_models: learn_trial) */
            if (kind == 1) {
                REAL cross = wx * a0y - wy * a0x, dot = wx * a0x + wy * a0y;
                REAL e = -ATAN2(cross, dot), clip = h[H_CLIP];
                e = e < clip ? e : clip;
                e = e > -clip ? e : -clip;
                h[H_XF] = h[H_AF] * h[H_XF] + h[H_BF] * e;
                h[H_XS] = h[H_AS] * h[H_XS] + h[H_BS] * e;
            } else if (kind == 2) {
                REAL b = h[H_SEEN] != 0 ? h[H_BASE] : ret;
                REAL g = xi / (h[H_SIGMA] * h[H_SIGMA]) * (ret - b);
                h[H_PHI] = (1 - h[H_DECAY]) * h[H_PHI] + h[H_LR] * g;
                h[H_BASE] = b + h[H_RATE] * (ret - b);
                h[H_SEEN] = 1;
            }
        }
    }
    return 0;
}

/* Every pair, OpenMP threads taking pairs dynamically (a pair's rows and human are its own). */
int CAT(tca_person_all_, SUFFIX)(int64_t P, int64_t N, int threads, const REAL *restrict pos0,
                                 const REAL *restrict target, const int64_t *restrict seeds,
                                 const int64_t *restrict hseeds, const REAL *restrict M0,
                                 const REAL *restrict prm, int64_t max_steps, int64_t kind, int64_t noise,
                                 REAL *restrict hum, REAL *restrict out, int64_t *restrict steps_out,
                                 int64_t D, const REAL *restrict coef, REAL *restrict step_out,
                                 int64_t record, REAL *restrict paths, REAL *restrict comp) {
    int rc = 0;
#ifdef _OPENMP
    int64_t per = 8, chunks = (P + per - 1) / per;
#pragma omp parallel for num_threads(threads) schedule(dynamic, 1) reduction(| : rc)
    for (int64_t k = 0; k < chunks; k++) {
        int64_t begin = k * per, end = (k + 1) * per;
        if (end > P) end = P;
        rc |= CAT(tca_person_, SUFFIX)(P, N, begin, end, pos0, target, seeds, hseeds, M0, prm, max_steps, kind,
                                       noise, hum, out, steps_out, D, coef, step_out, record, paths, comp);
    }
#else
    (void)threads;
    rc = CAT(tca_person_, SUFFIX)(P, N, 0, P, pos0, target, seeds, hseeds, M0, prm, max_steps, kind, noise, hum,
                                  out, steps_out, D, coef, step_out, record, paths, comp);
#endif
    return rc;
}
