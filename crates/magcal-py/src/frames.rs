//! `magcal.Frame` and `magcal.FrameDecoder`: the wire protocol through the core's decoders
//! (the one a rig's `[link]` picks, SPEC §9 and §11), so Python never re-implements it.

use magcal_core::acquisition::codec;
use magcal_core::acquisition::frame::Frame as CoreFrame;
use magcal_core::acquisition::link_decoder::LinkDecoder;
use magcal_core::acquisition::text::{TextFormat, encode_line};
use magcal_core::rig::{LinkConfig, LinkFormat};
use numpy::{IntoPyArray, PyArray1, PyArrayMethods};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::PyBytes;

use crate::core_error;
use crate::rig::Rig;

/// One sample of every channel as the firmware sends it: 3 counts per sensor, sensor 1
/// first.
#[pyclass(module = "magcal", frozen)]
pub struct Frame {
    pub(crate) frame: CoreFrame,
}

#[pymethods]
impl Frame {
    /// A frame of `counts` (integers 0 … 65535, 3 per sensor).
    #[new]
    #[pyo3(signature = (seq, counts, device_time_us=0))]
    fn new(seq: u32, counts: &Bound<'_, PyAny>, device_time_us: u32) -> PyResult<Frame> {
        let counts: Vec<u16> = match counts.cast::<PyArray1<u16>>() {
            Ok(a) => a
                .to_vec()
                .map_err(|e| PyValueError::new_err(e.to_string()))?,
            Err(_) => counts
                .extract()
                .map_err(|_| PyValueError::new_err("counts: integers 0 … 65535, 3 per sensor"))?,
        };
        if counts.is_empty() || !counts.len().is_multiple_of(3) {
            return Err(PyValueError::new_err(format!(
                "counts: {} values; a frame has 3 per sensor",
                counts.len()
            )));
        }
        Ok(Frame {
            frame: CoreFrame {
                seq,
                device_time_us,
                counts,
            },
        })
    }

    #[getter]
    fn seq(&self) -> u32 {
        self.frame.seq
    }

    /// The device's clock (µs, wraps).
    #[getter]
    fn device_time_us(&self) -> u32 {
        self.frame.device_time_us
    }

    /// The counts (uint16), sensor 1 x, y, z first.
    #[getter]
    fn counts<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<u16>> {
        self.frame.counts.clone().into_pyarray(py)
    }

    #[getter]
    fn sensor_count(&self) -> usize {
        self.frame.sensor_count()
    }

    /// The frame as `rig`'s `[link]` carries it (default: v1 bytes, SPEC §9, as the
    /// firmware kit sends them; a text link's line, SPEC §11), by the core's encoders.
    #[pyo3(signature = (rig=None))]
    fn encode<'py>(&self, py: Python<'py>, rig: Option<&Rig>) -> PyResult<Bound<'py, PyBytes>> {
        let link = rig.map(|r| &r.rig.link);
        let bytes = match link {
            Some(link) if link.format == LinkFormat::Text => {
                let format = TextFormat::new(link, self.frame.sensor_count());
                let mut out = Vec::new();
                encode_line(&format, &self.frame.counts, &mut out);
                out
            }
            _ => codec::encode_frame_to_vec(&self.frame).map_err(core_error)?,
        };
        Ok(PyBytes::new(py, &bytes))
    }

    fn __repr__(&self) -> String {
        format!(
            "Frame(seq={}, {} sensors)",
            self.frame.seq,
            self.frame.sensor_count()
        )
    }
}

/// Bytes from the link in, frames out: the decoder the rig's `[link]` picks (v1 frames or
/// text lines), for frames to be located with the rig's array — as `magcal track` reads its
/// port. Feed it whatever arrives; partial frames wait for the rest.
#[pyclass(module = "magcal")]
pub struct FrameDecoder {
    decoder: LinkDecoder,
    link: LinkConfig,
}

#[pymethods]
impl FrameDecoder {
    /// The decoder of `rig`'s `[link]` (default: the built-in rig's, v1 frames).
    #[new]
    #[pyo3(signature = (rig=None))]
    fn new(rig: Option<&Rig>) -> PyResult<FrameDecoder> {
        let rig = rig.map_or_else(magcal_core::rig::Rig::default_rig, |r| r.rig.clone());
        let decoder = LinkDecoder::for_array(&rig.link, rig.sensor_count()).map_err(core_error)?;
        Ok(FrameDecoder {
            decoder,
            link: rig.link,
        })
    }

    /// Decodes `data`; returns the frames completed by it, in order.
    fn feed(&mut self, data: &[u8]) -> Vec<Frame> {
        let mut out = Vec::new();
        self.decoder.feed(data, |frame| out.push(Frame { frame }));
        out
    }

    /// Forgets a partial frame (after a reconnect).
    fn reset_link(&mut self) {
        self.decoder.reset_link();
    }

    /// Good frames decoded so far.
    #[getter]
    fn frames(&self) -> u64 {
        self.decoder.frames()
    }

    /// The link's baud rate (`[link] baud`): what to open the port at.
    #[getter]
    fn baud(&self) -> u32 {
        self.link.baud
    }

    /// `"v1"` or `"text"`.
    #[getter]
    fn format(&self) -> &'static str {
        match self.link.format {
            LinkFormat::V1 => "v1",
            LinkFormat::Text => "text",
        }
    }
}
