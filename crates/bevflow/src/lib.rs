//! Coarse BEV-flow forecasting (FSF-Net, Appendix A). Placeholder skeleton.

/// Label of a free voxel.
pub const FREE: u8 = 17;

#[cfg(feature = "python")]
mod python {
    use pyo3::prelude::*;

    #[pymodule]
    fn _bevflow(m: &Bound<'_, PyModule>) -> PyResult<()> {
        m.add("FREE", super::FREE)?;
        Ok(())
    }
}
