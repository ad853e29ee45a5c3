//! Small dense symmetric positive-definite linear algebra (row-major `n × n`): an in-place
//! Cholesky factorisation, solves and the inverse. The camera block is at most a few
//! thousand parameters, where a plain cache-friendly loop is fast enough and avoids a heavy
//! dependency.

// Index loops mirror the matrix formulas (rows, columns, parameter blocks);
// `!(x > 0.0)` deliberately rejects NaN with the non-positive values.
#![allow(clippy::needless_range_loop, clippy::neg_cmp_op_on_partial_ord)]

/// `A = L Lᵀ` in place (lower triangle holds L; the upper triangle is left as is).
/// Returns the failing pivot index when A is not positive definite.
pub fn cholesky_in_place(a: &mut [f64], n: usize) -> Result<(), usize> {
    for j in 0..n {
        let (head, tail) = a.split_at_mut(j * n);
        let row_j = &mut tail[..n];
        // L[j][k] for k < j
        for k in 0..j {
            let row_k = &head[k * n..k * n + k + 1];
            let mut s = row_j[k];
            for i in 0..k {
                s -= row_j[i] * row_k[i];
            }
            row_j[k] = s / row_k[k];
        }
        let mut d = row_j[j];
        for i in 0..j {
            d -= row_j[i] * row_j[i];
        }
        if !(d > 0.0) || !d.is_finite() {
            return Err(j);
        }
        row_j[j] = d.sqrt();
    }
    Ok(())
}

/// Solves `L Lᵀ x = b` in place given the factor from [`cholesky_in_place`].
pub fn cholesky_solve(l: &[f64], n: usize, b: &mut [f64]) {
    for i in 0..n {
        let row = &l[i * n..i * n + i];
        let mut s = b[i];
        for (k, &lik) in row.iter().enumerate() {
            s -= lik * b[k];
        }
        b[i] = s / l[i * n + i];
    }
    for i in (0..n).rev() {
        let mut s = b[i];
        for k in i + 1..n {
            s -= l[k * n + i] * b[k];
        }
        b[i] = s / l[i * n + i];
    }
}

/// Inverse of an SPD matrix from its Cholesky factor (full symmetric result, row-major).
pub fn cholesky_inverse(l: &[f64], n: usize) -> Vec<f64> {
    // inv(L) by forward substitution, then inv(A) = inv(L)ᵀ inv(L).
    let mut li = vec![0.0; n * n];
    for j in 0..n {
        li[j * n + j] = 1.0 / l[j * n + j];
        for i in j + 1..n {
            let mut s = 0.0;
            for k in j..i {
                s -= l[i * n + k] * li[k * n + j];
            }
            li[i * n + j] = s / l[i * n + i];
        }
    }
    let mut out = vec![0.0; n * n];
    for i in 0..n {
        for j in 0..=i {
            let mut s = 0.0;
            for k in i..n {
                s += li[k * n + i] * li[k * n + j];
            }
            out[i * n + j] = s;
            out[j * n + i] = s;
        }
    }
    out
}

/// Inverse of a 6×6 SPD matrix; `None` if not positive definite.
pub fn inverse6(m: &[f64; 36]) -> Option<[f64; 36]> {
    let mut a = *m;
    cholesky_in_place(&mut a, 6).ok()?;
    let inv = cholesky_inverse(&a, 6);
    let mut out = [0.0; 36];
    out.copy_from_slice(&inv);
    Some(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Well-conditioned 5×5 system: a few ulps times the condition number.
    const TOL: f64 = 1e-12;

    #[test]
    fn solves_and_inverts() {
        let n = 5;
        let mut a = vec![0.0; n * n];
        for i in 0..n {
            for j in 0..n {
                a[i * n + j] =
                    1.0 / (1.0 + (i as f64 - j as f64).abs()) + if i == j { 2.0 } else { 0.0 };
            }
        }
        let x: Vec<f64> = (0..n).map(|i| i as f64 - 1.5).collect();
        let mut b: Vec<f64> = (0..n)
            .map(|i| (0..n).map(|j| a[i * n + j] * x[j]).sum())
            .collect();
        let mut l = a.clone();
        cholesky_in_place(&mut l, n).unwrap();
        cholesky_solve(&l, n, &mut b);
        for i in 0..n {
            assert!(
                (b[i] - x[i]).abs() < TOL,
                "x[{i}]: got {} want {} tol {TOL:e}",
                b[i],
                x[i]
            );
        }
        let inv = cholesky_inverse(&l, n);
        for i in 0..n {
            for j in 0..n {
                let s: f64 = (0..n).map(|k| a[i * n + k] * inv[k * n + j]).sum();
                let want = if i == j { 1.0 } else { 0.0 };
                assert!(
                    (s - want).abs() < TOL,
                    "(A·A⁻¹)[{i}][{j}] = {s} want {want} tol {TOL:e}"
                );
            }
        }
        let mut neg = a.clone();
        neg[2 * n + 2] = -10.0;
        assert_eq!(cholesky_in_place(&mut neg, n), Err(2));
    }
}
