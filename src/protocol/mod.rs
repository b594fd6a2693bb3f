//! What the nodes say to each other: the ROS 2 message types, the topic table, the rules of the
//! wire (ownership, handover, replay), samples split below one datagram, the map view, and the
//! DDS Security documents derived from the topic table. Free of DDS itself.

pub mod keystore;
pub mod mapview;
pub mod msgs;
pub mod parts;
pub mod topics;
pub mod wire;
