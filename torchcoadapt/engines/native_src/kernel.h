/* One dtype of the native rollout: included by rollout.c with REAL, SUFFIX, LOG, COS, SIN, SQRT set.
 *
 * Every trial of [begin, end) is simulated from its first step to its last, W trials at a time in
 * W lanes: when a lane's trial ends its sums are written out and the lane takes the next trial,
 * so no step is spent on an ended trial. Per step, with d = target - pos (fused.steps_block):
 *
 *     u = v_max d / |d|              the ideal human
 *     x = R(gamma_bias) u            the twisted joystick
 *     a = M0 x + sigma eps_t         the policy's action, eps_t the counter noise (noise.py)
 *     pos' = clamp(pos + a dt)
 *     r = (|d| - |d'|) / |pos' - pos|   0 without motion, clamped to [-1, 1]
 *
 * and the sums the scores and the estimators need (CARRY in fused.py). With D > 0 (G(PO)MDP) each
 * lane also keeps its trial's cumulated scores c_h += sum_q K_hq (e x^T)_q (K: the coefficients of
 * scores.score_coefficients, per learner) and adds, per learner p and step t, into
 * step_out[p, t, :] = [rho, c rho (D), c^2 rho (D), c^2 (D), c (D), tail c^2 (D), tail c (D)],
 * rho = gamma^t r_t; the tails take an ended trial's last c at its step count, for the steps after
 * its end (summed up by the caller). A learner's trials must all lie in one call's [begin, end).
 * The first `record` trials (learner 0's) write their positions to paths[i, t, :] (record, T + 1, 2),
 * each held at its last one after its trial's end (hold_path).
 */

#define CAT_(a, b) a##b
#define CAT(a, b) CAT_(a, b)

/* eps_t of each lane: Box-Muller on the two uniforms of (seed_a, seed_b, t) (noise.py). */
static void CAT(lane_noise, SUFFIX)(const uint32_t *restrict sa, const uint32_t *restrict sb,
                                    const int64_t *restrict t, REAL *restrict ex, REAL *restrict ey) {
#pragma omp simd
    for (int l = 0; l < W; l++) {
        uint32_t tt = (uint32_t)t[l];
        uint32_t c0 = h32(2u * tt + 1u), c1 = h32(2u * tt + 2u);
        uint32_t b0 = h32(sb[l] ^ h32(sa[l] ^ c0)), b1 = h32(sb[l] ^ h32(sa[l] ^ c1));
        REAL u1 = (REAL)(int32_t)((b0 >> 9) * 2u + 1u) * (REAL)0x1p-24;
        REAL u2 = (REAL)(int32_t)(b1 >> 8) * (REAL)0x1p-24;
        REAL radius = SQRT((REAL)-2.0 * LOG(u1));
        REAL angle = (REAL)TCA_TWO_PI * u2;
        ex[l] = radius * COS(angle);
        ey[l] = radius * SIN(angle);
    }
}

/* A recorded trial's positions row[t, :] (T + 1, 2) after its end at step `last`: its last one. */
static void CAT(hold_path, SUFFIX)(REAL *restrict row, int64_t last, int64_t max_steps) {
    for (int64_t s = last + 1; s <= max_steps; s++) {
        row[2 * s] = row[2 * last];
        row[2 * s + 1] = row[2 * last + 1];
    }
}

int CAT(tca_rollout_, SUFFIX)(int64_t B, int64_t N, int64_t begin, int64_t end,
                              const REAL *restrict pos0, const REAL *restrict target,
                              const int64_t *restrict seeds, const REAL *restrict M0,
                              const REAL *restrict prm, int64_t max_steps, REAL *restrict out,
                              int64_t *restrict steps_out, int64_t D, const REAL *restrict coef,
                              REAL *restrict step_out, int64_t record, REAL *restrict paths) {
    /* prm: twist (4, row-major), sigma (2), v_max, dt, lo, hi, target_radius, gamma, tiny */
    if (D < 0 || D > DMAX) return 2;
    const int64_t S = 1 + 6 * D; /* columns of step_out */
    const REAL t00 = prm[0], t01 = prm[1], t10 = prm[2], t11 = prm[3], s0 = prm[4], s1 = prm[5];
    const REAL v_max = prm[6], dt = prm[7], lo = prm[8], hi = prm[9], rad = prm[10], gamma = prm[11];
    const REAL tiny = prm[12];
    /* the lanes: one trial each */
    REAL px[W], py[W], tx[W], ty[W], d[W], m0[W], m1[W], m2[W], m3[W], disc[W];
    REAL ret[W], rsum[W], path[W], a0x[W], a0y[W], ex[W], ey[W], dstart[W];
    REAL see_x[W], see_y[W], sex_xx[W], sex_xy[W], sex_yx[W], sex_yy[W], sxx_xx[W], sxx_xy[W], sxx_yy[W];
    uint32_t sa[W], sb[W];
    int64_t t[W], idx[W];
    int32_t act[W];
    REAL c[DMAX][W], kq[4 * DMAX][W], rho[W], jx[W], jy[W]; /* G(PO)MDP: cumulated scores, coefficients,
                                                             gamma^t r_t, the step's joystick */
    int32_t was[W]; /* the lane's trial was live at the step just taken */
    int64_t next = begin;
    for (int l = 0; l < W; l++) { idx[l] = -1; act[l] = 0; t[l] = 0; }
    for (;;) {
        int any = 0;
        for (int l = 0; l < W; l++) {
            if (act[l]) { any = 1; continue; }
            if (idx[l] >= 0) { /* the lane's trial ended: write its results */
                int64_t i = idx[l];
                REAL v[NOUT_] = {ret[l], rsum[l], path[l], see_x[l], see_y[l],
                                 sex_xx[l], sex_xy[l], sex_yx[l], sex_yy[l], sxx_xx[l], sxx_xy[l],
                                 sxx_xy[l], sxx_yy[l], a0x[l], a0y[l], dstart[l], d[l]};
                for (int q = 0; q < NOUT_; q++) out[q * B + i] = v[q];
                steps_out[i] = t[l];
                if (D > 0 && t[l] < max_steps) { /* the steps after its end: its last c counts */
                    REAL *row = step_out + ((i / N) * max_steps + t[l]) * S;
                    for (int64_t h = 0; h < D; h++) {
                        row[1 + 4 * D + h] += c[h][l] * c[h][l];
                        row[1 + 5 * D + h] += c[h][l];
                    }
                }
                idx[l] = -1;
            }
            while (next < end) { /* take the next trial; one that starts ended has no step */
                int64_t i = next++;
                REAL x0 = pos0[2 * i], y0 = pos0[2 * i + 1], gx = target[2 * i], gy = target[2 * i + 1];
                REAL qx = gx - x0, qy = gy - y0;
                REAL d0 = SQRT(qx * qx + qy * qy);
                if (d0 <= rad || max_steps <= 0) {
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
                int64_t p = i / N;
                idx[l] = i; act[l] = 1; t[l] = 0; any = 1;
                px[l] = x0; py[l] = y0; tx[l] = gx; ty[l] = gy; d[l] = d0; dstart[l] = d0;
                m0[l] = M0[4 * p]; m1[l] = M0[4 * p + 1]; m2[l] = M0[4 * p + 2]; m3[l] = M0[4 * p + 3];
                disc[l] = 1; ret[l] = 0; rsum[l] = 0; path[l] = 0; a0x[l] = 0; a0y[l] = 0;
                if (i < record) { paths[i * (max_steps + 1) * 2] = x0; paths[i * (max_steps + 1) * 2 + 1] = y0; }
                see_x[l] = see_y[l] = sex_xx[l] = sex_xy[l] = sex_yx[l] = sex_yy[l] = 0;
                sxx_xx[l] = sxx_xy[l] = sxx_yy[l] = 0;
                sa[l] = (uint32_t)seeds[i]; sb[l] = (uint32_t)seeds[B + i];
                for (int64_t h = 0; h < D; h++) {
                    c[h][l] = 0;
                    for (int q = 0; q < 4; q++) kq[4 * h + q][l] = coef[(p * D + h) * 4 + q];
                }
                break;
            }
        }
        if (!any) break;
        CAT(lane_noise, SUFFIX)(sa, sb, t, ex, ey);
#pragma omp simd
        for (int l = 0; l < W; l++) { /* one step of every lane; an idle lane's result is discarded */
            REAL x = px[l], y = py[l], dl = d[l];
            REAL scale = v_max / (dl > tiny ? dl : tiny);
            REAL ux = (tx[l] - x) * scale, uy = (ty[l] - y) * scale;
            REAL xx = t00 * ux + t01 * uy, xy = t10 * ux + t11 * uy;
            REAL mx = m0[l] * xx + m1[l] * xy, my = m2[l] * xx + m3[l] * xy;
            REAL e_x = s0 * ex[l], e_y = s1 * ey[l];
            REAL ax = mx + e_x, ay = my + e_y;
            REAL nx = x + ax * dt, ny = y + ay * dt;
            nx = nx < lo ? lo : nx; nx = nx > hi ? hi : nx;
            ny = ny < lo ? lo : ny; ny = ny > hi ? hi : ny;
            REAL gx = tx[l] - nx, gy = ty[l] - ny, vx = nx - x, vy = ny - y;
            REAL dn = SQRT(gx * gx + gy * gy), tr = SQRT(vx * vx + vy * vy);
            REAL r = (dl - dn) / (tr > tiny ? tr : tiny);
            r = r < -1 ? -1 : r; r = r > 1 ? 1 : r;
            r = tr > 0 ? r : 0;
            int32_t on = act[l];
            int32_t first = t[l] == 0;
            was[l] = on;
            rho[l] = on ? disc[l] * r : 0;
            jx[l] = xx; jy[l] = xy; /* the joystick of this step, for the cumulated scores below */
            a0x[l] = first ? ax : a0x[l]; a0y[l] = first ? ay : a0y[l];
            ret[l] = on ? ret[l] + disc[l] * r : ret[l];
            rsum[l] = on ? rsum[l] + r : rsum[l];
            path[l] = on ? path[l] + tr : path[l];
            disc[l] = on ? disc[l] * gamma : disc[l];
            see_x[l] = on ? see_x[l] + e_x * e_x : see_x[l];
            see_y[l] = on ? see_y[l] + e_y * e_y : see_y[l];
            sex_xx[l] = on ? sex_xx[l] + e_x * xx : sex_xx[l];
            sex_xy[l] = on ? sex_xy[l] + e_x * xy : sex_xy[l];
            sex_yx[l] = on ? sex_yx[l] + e_y * xx : sex_yx[l];
            sex_yy[l] = on ? sex_yy[l] + e_y * xy : sex_yy[l];
            sxx_xx[l] = on ? sxx_xx[l] + xx * xx : sxx_xx[l];
            sxx_xy[l] = on ? sxx_xy[l] + xx * xy : sxx_xy[l];
            sxx_yy[l] = on ? sxx_yy[l] + xy * xy : sxx_yy[l];
            px[l] = on ? nx : x; py[l] = on ? ny : y; d[l] = on ? dn : dl;
            int64_t tn = on ? t[l] + 1 : t[l];
            t[l] = tn;
            act[l] = on & (dn > rad) & (tn < max_steps);
        }
        for (int64_t h = 0; h < D; h++) { /* G(PO)MDP: c_h += sum_q K_hq (e x^T)_q, lanes in SIMD */
#pragma omp simd
            for (int l = 0; l < W; l++) {
                REAL e_x = s0 * ex[l], e_y = s1 * ey[l], xx = jx[l], xy = jy[l];
                REAL inc = kq[4 * h][l] * e_x * xx + kq[4 * h + 1][l] * e_x * xy + kq[4 * h + 2][l] * e_y * xx +
                           kq[4 * h + 3][l] * e_y * xy;
                c[h][l] = was[l] ? c[h][l] + inc : c[h][l];
            }
        }
        for (int l = 0; l < W && record > 0; l++) { /* the recorded trials' new positions */
            if (!was[l] || idx[l] >= record) continue;
            REAL *row = paths + idx[l] * (max_steps + 1) * 2;
            row[2 * t[l]] = px[l]; row[2 * t[l] + 1] = py[l];
            if (!act[l]) CAT(hold_path, SUFFIX)(row, t[l], max_steps); /* its trial ended here */
        }
        if (D > 0) { /* this step's sums per learner: lanes of one learner may share a row */
            for (int l = 0; l < W; l++) {
                if (!was[l]) continue;
                REAL *row = step_out + ((idx[l] / N) * max_steps + (t[l] - 1)) * S;
                row[0] += rho[l];
                for (int64_t h = 0; h < D; h++) {
                    REAL ch = c[h][l], c2 = ch * ch;
                    row[1 + h] += ch * rho[l];
                    row[1 + D + h] += c2 * rho[l];
                    row[1 + 2 * D + h] += c2;
                    row[1 + 3 * D + h] += ch;
                }
            }
        }
    }
    return 0;
}

/* The whole batch, split into one contiguous range of trials per OpenMP thread. Built with
 * -fopenmp, the kernel shares the OpenMP runtime torch has loaded (same soname), so its threads
 * are torch's own: no second pool competing for the cores with torch's spinning one. */
int CAT(tca_rollout_all_, SUFFIX)(int64_t B, int64_t N, int threads,
                                  const REAL *restrict pos0, const REAL *restrict target,
                                  const int64_t *restrict seeds, const REAL *restrict M0,
                                  const REAL *restrict prm, int64_t max_steps, REAL *restrict out,
                                  int64_t *restrict steps_out, int64_t D, const REAL *restrict coef,
                                  REAL *restrict step_out, int64_t record, REAL *restrict paths) {
    int rc = 0;
#ifdef _OPENMP
    /* Chunks of at least CHUNK trials (whole learners with step sums: a learner's rows are written
     * by one thread only), taken dynamically: a thread whose core is busy with another process
     * takes fewer, instead of holding the others up at the end. */
    int64_t P = B / N, unit = D > 0 ? N : 1, per = (CHUNK + unit - 1) / unit;
    int64_t units = D > 0 ? P : B, chunks = (units + per - 1) / per;
#pragma omp parallel for num_threads(threads) schedule(dynamic, 1) reduction(| : rc)
    for (int64_t k = 0; k < chunks; k++) {
        int64_t begin = k * per * unit, end = (k + 1) * per * unit;
        if (end > B) end = B;
        rc |= CAT(tca_rollout_, SUFFIX)(B, N, begin, end, pos0, target, seeds, M0, prm, max_steps, out, steps_out,
                                        D, coef, step_out, record, paths);
    }
#else
    (void)threads;
    rc = CAT(tca_rollout_, SUFFIX)(B, N, 0, B, pos0, target, seeds, M0, prm, max_steps, out, steps_out, D, coef,
                                   step_out, record, paths);
#endif
    return rc;
}
