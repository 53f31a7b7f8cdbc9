//! An in-place copy of one tensor's storage into another's, for buffers whose device addresses
//! must not change (the static buffers a CUDA graph replays, [`crate::graph`]).
//!
//! candle has no in-place assignment into a strided view (`slice_set` wants both sides
//! contiguous). The tensors copied here are the outputs of the same ops on other data, so they
//! have the same layout over storages of the same size: copying the whole storage copies the
//! view whatever its strides.

use candle_core::backend::BackendStorage;
#[cfg(feature = "cuda")]
use candle_core::CudaStorage;
use candle_core::{bail, CpuStorage, Layout, Result, Tensor};

/// Overwrites `dst`'s storage with `src`'s. Both must have the same dtype, the same layout
/// (shape, strides and offset) and storages of the same size; `what` names the buffer in errors.
/// When the two already share their storage (a weight both read), nothing is copied.
pub fn copy_into(dst: &Tensor, src: &Tensor, what: &str) -> Result<()> {
    if dst.dtype() != src.dtype() {
        bail!("{what}: a {:?} buffer cannot take a {:?} tensor", dst.dtype(), src.dtype());
    }
    let (dl, sl) = (dst.layout(), src.layout());
    if dl.dims() != sl.dims() || dl.stride() != sl.stride() || dl.start_offset() != sl.start_offset() {
        bail!(
            "{what}: the buffer has shape {:?} (strides {:?}, offset {}), the tensor {:?} (strides {:?}, offset {})",
            dl.dims(),
            dl.stride(),
            dl.start_offset(),
            sl.dims(),
            sl.stride(),
            sl.start_offset()
        );
    }
    if storage_address(dst) == storage_address(src) {
        return Ok(());
    }
    dst.inplace_op2(src, &CopyStorage { what })
}

/// Where a tensor's storage lives: equal for tensors that share it.
pub(crate) fn storage_address(t: &Tensor) -> usize {
    let (storage, _) = t.storage_and_layout();
    std::ptr::from_ref(&*storage).addr()
}

struct CopyStorage<'a> {
    what: &'a str,
}

fn cpu_len(s: &CpuStorage) -> usize {
    match s {
        CpuStorage::U8(v) => v.len(),
        CpuStorage::U32(v) => v.len(),
        CpuStorage::I16(v) => v.len(),
        CpuStorage::I32(v) => v.len(),
        CpuStorage::I64(v) => v.len(),
        CpuStorage::BF16(v) => v.len(),
        CpuStorage::F16(v) => v.len(),
        CpuStorage::F32(v) => v.len(),
        CpuStorage::F64(v) => v.len(),
        _ => 0,
    }
}

impl candle_core::InplaceOp2 for CopyStorage<'_> {
    fn name(&self) -> &'static str {
        "copy-into"
    }

    fn cpu_fwd(&self, dst: &mut CpuStorage, _: &Layout, src: &CpuStorage, _: &Layout) -> Result<()> {
        let (dn, sn) = (cpu_len(dst), cpu_len(src));
        if dn != sn {
            bail!("{}: the buffer's storage holds {dn} values, the tensor's {sn}", self.what);
        }
        match (dst, src) {
            (CpuStorage::F32(d), CpuStorage::F32(s)) => d.copy_from_slice(s),
            (CpuStorage::BF16(d), CpuStorage::BF16(s)) => d.copy_from_slice(s),
            (CpuStorage::F16(d), CpuStorage::F16(s)) => d.copy_from_slice(s),
            (CpuStorage::U32(d), CpuStorage::U32(s)) => d.copy_from_slice(s),
            (CpuStorage::I64(d), CpuStorage::I64(s)) => d.copy_from_slice(s),
            (d, _) => bail!("{}: copying {:?} buffers is not supported", self.what, d.dtype()),
        }
        Ok(())
    }

    #[cfg(feature = "cuda")]
    fn cuda_fwd(&self, dst: &mut CudaStorage, _: &Layout, src: &CudaStorage, _: &Layout) -> Result<()> {
        super::cuda::copy_storage(dst, src, self.what)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, IndexOp};

    #[test]
    fn copies_strided_views_in_place_and_refuses_other_layouts() -> Result<()> {
        let dev = Device::Cpu;
        let buffer = Tensor::zeros((2, 6), candle_core::DType::F32, &dev)?;
        let view = buffer.narrow(1, 2, 3)?; // strided: rows of 3 within rows of 6
        let data = Tensor::arange(0f32, 12., &dev)?.reshape((2, 6))?;
        copy_into(&view, &data.narrow(1, 2, 3)?, "view")?;
        // The handle is the same storage: the view and the whole buffer show the copy.
        assert_eq!(view.to_vec2::<f32>()?, vec![vec![2., 3., 4.], vec![8., 9., 10.]]);
        assert_eq!(buffer.i(1)?.to_vec1::<f32>()?, vec![6., 7., 8., 9., 10., 11.]);

        let e = copy_into(&view, &data.narrow(1, 1, 3)?, "view").unwrap_err().to_string();
        assert!(e.contains("view") && e.contains("offset 2") && e.contains("offset 1"), "{e}");
        let e =
            copy_into(&buffer, &data.to_dtype(candle_core::DType::BF16)?, "buffer").unwrap_err().to_string();
        assert!(e.contains("buffer") && e.contains("BF16"), "{e}");
        let e = copy_into(
            &buffer,
            &Tensor::zeros((3, 6), candle_core::DType::F32, &dev)?.narrow(0, 0, 2)?,
            "buf",
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("12 values") && e.contains("18"), "{e}");
        // A tensor copied onto itself (one storage) is left as it is.
        copy_into(&data, &data, "self")?;
        assert_eq!(data.i(0)?.to_vec1::<f32>()?[5], 5.);
        Ok(())
    }
}
