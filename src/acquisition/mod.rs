//! Acquisition: frames from the array's serial link, the simulator or a recording, all behind
//! one [`source::FrameSource`] interface.

pub mod frame;
pub mod source;
