//! Dense kernels on plain slices for the learner's fused ops
//! ([`super::twin_heads`], [`super::gru`]): strided matrix views and a matrix
//! product by the `gemm` crate (the kernels candle's CPU matmul calls), without
//! candle's per-op allocation and bookkeeping.

use candle_core::{CpuStorage, Layout, Result};

/// A read-only strided matrix view: element (i, j) is data[i * rs + j * cs].
#[derive(Clone, Copy)]
pub(crate) struct Mat<'a> {
    data: &'a [f32],
    rows: usize,
    cols: usize,
    rs: usize,
    cs: usize,
}

impl<'a> Mat<'a> {
    /// A contiguous row-major [rows, cols] matrix.
    pub(crate) fn rows(data: &'a [f32], rows: usize, cols: usize) -> Self {
        assert_eq!(data.len(), rows * cols, "matrix data length");
        Mat {
            data,
            rows,
            cols,
            rs: cols,
            cs: 1,
        }
    }

    pub(crate) fn t(self) -> Self {
        Mat {
            rows: self.cols,
            cols: self.rows,
            rs: self.cs,
            cs: self.rs,
            ..self
        }
    }

    /// Columns start..start + len of a row-major matrix.
    pub(crate) fn columns(self, start: usize, len: usize) -> Self {
        assert!(self.cs == 1 && start + len <= self.cols, "column block");
        Mat {
            data: &self.data[start..],
            cols: len,
            ..self
        }
    }

    /// Every element the view addresses lies inside `data`.
    fn in_bounds(&self) -> bool {
        self.rows == 0
            || self.cols == 0
            || (self.rows - 1) * self.rs + (self.cols - 1) * self.cs < self.data.len()
    }
}

/// A writable row-major view with row stride `rs` (a column block of a wider matrix).
pub(crate) struct MatMut<'a> {
    data: &'a mut [f32],
    rows: usize,
    cols: usize,
    rs: usize,
}

impl<'a> MatMut<'a> {
    pub(crate) fn rows(data: &'a mut [f32], rows: usize, cols: usize) -> Self {
        assert_eq!(data.len(), rows * cols, "matrix data length");
        MatMut {
            data,
            rows,
            cols,
            rs: cols,
        }
    }

    pub(crate) fn columns(self, start: usize, len: usize) -> Self {
        assert!(start + len <= self.cols, "column block");
        MatMut {
            data: &mut self.data[start..],
            cols: len,
            ..self
        }
    }
}

/// dst = a b, or dst += a b with `accumulate`.
pub(crate) fn gemm_into(dst: MatMut, a: Mat, b: Mat, accumulate: bool) {
    assert!(
        a.cols == b.rows && dst.rows == a.rows && dst.cols == b.cols,
        "gemm shapes [{}, {}] x [{}, {}] -> [{}, {}]",
        a.rows,
        a.cols,
        b.rows,
        b.cols,
        dst.rows,
        dst.cols
    );
    assert!(a.in_bounds() && b.in_bounds(), "gemm operand views");
    if dst.rows == 0 || dst.cols == 0 {
        return;
    }
    assert!(
        (dst.rows - 1) * dst.rs + dst.cols <= dst.data.len(),
        "gemm destination view"
    );
    if a.cols == 0 {
        if !accumulate {
            for r in 0..dst.rows {
                dst.data[r * dst.rs..r * dst.rs + dst.cols].fill(0.0);
            }
        }
        return;
    }
    // SAFETY: the asserts above keep every element the three strided views
    // address inside their slices; `dst` is borrowed mutably, so it aliases
    // neither operand.
    unsafe {
        gemm::gemm(
            dst.rows,
            dst.cols,
            a.cols,
            dst.data.as_mut_ptr(),
            1,
            dst.rs as isize,
            accumulate,
            a.data.as_ptr(),
            a.cs as isize,
            a.rs as isize,
            b.data.as_ptr(),
            b.cs as isize,
            b.rs as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        )
    }
}

/// `rows` copies of `v`, row-major (a bias broadcast over the batch).
pub(crate) fn repeat_rows(v: &[f32], rows: usize) -> Vec<f32> {
    let mut out = Vec::with_capacity(rows * v.len());
    for _ in 0..rows {
        out.extend_from_slice(v);
    }
    out
}

/// A contiguous f32 slice of a CPU storage.
pub(crate) fn f32_slice<'a>(s: &'a CpuStorage, l: &Layout) -> Result<&'a [f32]> {
    let CpuStorage::F32(v) = s else {
        candle_core::bail!("fused learner op: f32 inputs only");
    };
    let Some((a, b)) = l.contiguous_offsets() else {
        candle_core::bail!("fused learner op: inputs must be contiguous");
    };
    Ok(&v[a..b])
}
