//! Any text given as a session's `exclusions.toml` either loads or gives an error naming the
//! file; loaded exclusions are consistent (every item counted once, a rig's channels found for
//! each excluded sensor), and written with `to_toml_string` they load again to equal ones.
#![no_main]

use libfuzzer_sys::fuzz_target;
use magcal_core::exclusions::SuggestedExclusions;
use magcal_core::rig::Rig;
use magcal_fuzz::check_error_message;

const ORIGIN: &str = "fuzz-exclusions.toml";

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let exclusions = match SuggestedExclusions::from_toml_str(text, ORIGIN) {
        Ok(x) => x,
        Err(e) => {
            check_error_message(&e.to_string(), ORIGIN);
            return;
        }
    };
    let n = exclusions.items.len();
    assert_eq!(
        exclusions.sensor_ids().len()
            + exclusions.channels().len()
            + exclusions.pose_indices().len(),
        n
    );
    assert_eq!(exclusions.is_empty(), n == 0);
    let rig = Rig::default_rig();
    let channels = exclusions.all_channels(&rig);
    assert!(channels.windows(2).all(|w| w[0] < w[1]));
    for id in exclusions.sensor_ids() {
        if let Some(i) = rig.sensor_index(id) {
            assert!(channels.contains(&(3 * i)));
        }
    }

    let written = exclusions.to_toml_string();
    let back = match SuggestedExclusions::from_toml_str(&written, "rewritten.toml") {
        Ok(back) => back,
        Err(e) => panic!("loaded exclusions written out do not load again: {e}\n{written}"),
    };
    assert_eq!(back, exclusions, "exclusions changed by a write and load");
    assert_eq!(
        back.to_toml_string(),
        written,
        "writing is not a fixed point"
    );
});
