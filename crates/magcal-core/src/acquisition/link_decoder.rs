//! The decoder a link needs, chosen from the rig's `[link]`: v1 frames or text lines. The
//! serial source and the replay of a raw recording use the same choice, so a recording of a
//! text link replays as it was received.

use crate::acquisition::SourceError;
use crate::acquisition::codec::{Decoder, MAX_SENSORS_PER_FRAME};
use crate::acquisition::frame::Frame;
use crate::acquisition::text::{TextDecoder, TextFormat};
use crate::rig::{LinkConfig, LinkFormat};

/// The sensor count a decoder of frames to be located with an array of `array_sensors` is
/// given: none for v1 frames, whose size is in each frame, so that another array's frames are
/// delivered and refused by name ([`crate::tracking::check_frame`]) rather than dropped as
/// noise; the array's for text lines, which carry no size.
pub fn sensor_count_for_array(link: &LinkConfig, array_sensors: usize) -> Option<usize> {
    match link.format {
        LinkFormat::V1 => None,
        LinkFormat::Text => Some(array_sensors),
    }
}

#[derive(Debug, Clone)]
pub enum LinkDecoder {
    V1(Decoder),
    Text(TextDecoder),
}

impl LinkDecoder {
    /// A decoder for `link`. A text link needs the sensor count (its lines have no size
    /// field); v1 takes any count when `sensor_count` is `None`.
    pub fn new(link: &LinkConfig, sensor_count: Option<usize>) -> Result<LinkDecoder, SourceError> {
        if let Some(n) = sensor_count
            && !(1..=MAX_SENSORS_PER_FRAME).contains(&n)
        {
            return Err(SourceError::Config(format!(
                "sensor count {n} is outside 1…{MAX_SENSORS_PER_FRAME}"
            )));
        }
        Ok(match (link.format, sensor_count) {
            (LinkFormat::V1, Some(n)) => LinkDecoder::V1(Decoder::with_sensor_count(n)),
            (LinkFormat::V1, None) => LinkDecoder::V1(Decoder::new()),
            (LinkFormat::Text, Some(n)) => {
                LinkDecoder::Text(TextDecoder::new(TextFormat::new(link, n)))
            }
            (LinkFormat::Text, None) => {
                return Err(SourceError::Config(
                    "a text link needs the rig's sensor count".into(),
                ));
            }
        })
    }

    /// The decoder for frames to be located with an array of `array_sensors`
    /// ([`sensor_count_for_array`]): what `magcal track` reads its port with.
    pub fn for_array(link: &LinkConfig, array_sensors: usize) -> Result<LinkDecoder, SourceError> {
        LinkDecoder::new(link, sensor_count_for_array(link, array_sensors))
    }

    pub fn feed(&mut self, bytes: &[u8], sink: impl FnMut(Frame)) {
        match self {
            LinkDecoder::V1(d) => d.feed(bytes, sink),
            LinkDecoder::Text(d) => d.feed(bytes, sink),
        }
    }

    pub fn reset_link(&mut self) {
        match self {
            LinkDecoder::V1(d) => d.reset_link(),
            LinkDecoder::Text(d) => d.reset_link(),
        }
    }

    /// Good frames delivered so far.
    pub fn frames(&self) -> u64 {
        match self {
            LinkDecoder::V1(d) => d.stats().frames,
            LinkDecoder::Text(d) => d.stats().frames,
        }
    }

    /// What a good unit of this link is called, for messages.
    pub fn unit_name(&self) -> &'static str {
        match self {
            LinkDecoder::V1(_) => "v1 frame",
            LinkDecoder::Text(_) => "line the rig's [link] accepts",
        }
    }
}
