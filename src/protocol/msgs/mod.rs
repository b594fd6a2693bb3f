//! ROS 2 message types, generated at build time from the interface package in `msg/`
//! (`ridematch_msgs`) and the standard definitions vendored in `src/protocol/msgs/std/`, so the Rust
//! structs and the `.msg` files cannot drift: the field order of each struct *is* the `.msg`
//! order, which is what CDR (the ROS 2 wire format) serialises.
//!
//! [`cdr_encode`] / [`cdr_decode`] give the exact bytes DDS carries and MCAP stores:
//! a 4-byte encapsulation header (`00 01 00 00` = CDR little-endian) then the XCDR1 body.

use anyhow::{bail, Context, Result};
use byteorder::LittleEndian;
use serde::{de::DeserializeOwned, Serialize};

include!(concat!(env!("OUT_DIR"), "/msgs.rs"));

/// What every generated type knows about its interface file.
pub trait RosMessage: Serialize + DeserializeOwned {
    /// ROS package, e.g. `ridematch_msgs`.
    const PACKAGE: &'static str;
    /// `msg` or `srv`.
    const KIND: &'static str;
    /// Type name within the package, e.g. `RideRequest` (`MatchBatch_Request` for a service part).
    const NAME: &'static str;
    /// The ros2msg definition with its dependencies appended (the MCAP schema of the type).
    const DEFINITION: &'static str;
    /// Field names in `.msg` order.
    const FIELDS: &'static [&'static str];
    /// RIHS01 type hash (REP 2011), as rosidl computes it from the same definition.
    const TYPE_HASH: &'static str;

    /// Every bounded string and sequence (`string<=N`, `T[<=N]` in the `.msg` file) within its
    /// bound, nested messages included. CDR carries bounded fields like unbounded ones, so a
    /// decoder accepts any length: a node checks this on everything it receives.
    fn check_bounds(&self) -> Result<(), String> {
        Ok(())
    }

    /// The simulated time the message belongs to (its `stamp`; a Clock's `clock`), if it has one.
    fn sim_stamp(&self) -> Option<&builtin_interfaces::Time> {
        None
    }

    /// `pkg/msg/Name`, the name ROS 2 tools (and rosbag2) use.
    fn ros_type() -> String {
        format!("{}/{}/{}", Self::PACKAGE, Self::KIND, Self::NAME)
    }
    /// `pkg::msg::dds_::Name_`, the DDS type name on the wire.
    fn dds_type() -> String {
        format!("{}::{}::dds_::{}_", Self::PACKAGE, Self::KIND, Self::NAME)
    }
}

/// CDR encapsulation header: representation id CDR_LE, no options.
pub const CDR_LE_HEADER: [u8; 4] = [0x00, 0x01, 0x00, 0x00];

/// Serialises a message to CDR little-endian with its encapsulation header.
pub fn cdr_encode<T: Serialize>(msg: &T) -> Result<Vec<u8>> {
    let mut out = CDR_LE_HEADER.to_vec();
    out.extend(cdr_encoding::to_vec::<T, LittleEndian>(msg).context("CDR serialisation")?);
    Ok(out)
}

/// Parses CDR bytes with an encapsulation header (little- or big-endian). Trailing padding is
/// allowed; a truncated or mistyped payload is an error.
pub fn cdr_decode<T: DeserializeOwned>(bytes: &[u8]) -> Result<T> {
    if bytes.len() < 4 {
        bail!(
            "CDR payload of {} bytes has no encapsulation header",
            bytes.len()
        );
    }
    let body = &bytes[4..];
    let (value, _) = match bytes[..2] {
        [0x00, 0x01] => cdr_encoding::from_bytes::<T, LittleEndian>(body),
        [0x00, 0x00] => cdr_encoding::from_bytes::<T, byteorder::BigEndian>(body),
        [a, b] => bail!("unsupported CDR representation {a:#04x}{b:02x} (only plain CDR / XCDR1)"),
        _ => unreachable!(),
    }
    .map_err(|e| anyhow::anyhow!("CDR decode of {}: {e}", std::any::type_name::<T>()))?;
    Ok(value)
}

/// Sim time of a tick (whole seconds since the episode start).
pub fn stamp(tick: u32) -> builtin_interfaces::Time {
    builtin_interfaces::Time {
        sec: tick as i32,
        nanosec: 0,
    }
}

/// The tick a stamp denotes, if it is a whole non-negative second.
pub fn tick_of(stamp: &builtin_interfaces::Time) -> Option<u32> {
    (stamp.sec >= 0 && stamp.nanosec == 0).then_some(stamp.sec as u32)
}
