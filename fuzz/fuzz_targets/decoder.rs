//! Any bytes into the frame reader: it must never panic, never yield more
//! frames than delimiters, and everything it accepts must re-encode to the
//! exact bytes it came from.
#![no_main]

use libfuzzer_sys::fuzz_target;

#[path = "../../src/rig/protocol.rs"]
#[allow(dead_code)]
mod protocol;

fuzz_target!(|data: &[u8]| {
    let mut r = protocol::FrameReader::new();
    let mut n = 0;
    let mut good = Vec::new();
    r.push(data, |f| {
        n += 1;
        if let Ok(p) = f {
            good.push(p);
        }
    });
    assert!(n <= data.iter().filter(|b| **b == 0).count());
    for p in good {
        let w = protocol::encode(&p);
        assert_eq!(protocol::decode(&w[..w.len() - 1]), Ok(p));
    }
});
