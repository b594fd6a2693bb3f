//! The Foxglove WebSocket protocol (v1: subprotocols `foxglove.sdk.v1` and
//! `foxglove.websocket.v1`), as far as a live view of ridematch needs it, without sockets: the
//! server's messages as the bytes they go out as, and a viewer's subscriptions as it asks for
//! them. [`super::LiveServer`] carries these over WebSocket.
//!
//! The subset: `serverInfo` (capability `time`), `advertise` (one channel per recorded topic,
//! encoding `cdr`, schema encoding `ros2msg`, the schema text the bag stores), `subscribe` /
//! `unsubscribe` from the viewer, binary message data (opcode 1) and time (opcode 2), and
//! `status` to tell a viewer what it lost. A viewer's other requests (publishing, parameters,
//! services) are answered with a status saying they are not offered.

use crate::protocol::topics::Topic;
use serde::Deserialize;
use serde_json::json;
use std::collections::HashMap;

/// The subprotocols this server speaks, preferred first: the Foxglove SDK's and the older
/// `ws-protocol` name, which Foxglove and Lichtblick releases before 2026 offer. Both carry the
/// same messages for what this server does.
pub const SUBPROTOCOLS: [&str; 2] = ["foxglove.sdk.v1", "foxglove.websocket.v1"];

/// Binary opcodes of the server's messages.
const OP_MESSAGE_DATA: u8 = 0x01;
const OP_TIME: u8 = 0x02;

/// The subprotocol to answer a `Sec-WebSocket-Protocol` request header with (`None`: none of
/// ours is offered).
pub fn choose_subprotocol(offered: &str) -> Option<&'static str> {
    let offered: Vec<&str> = offered.split(',').map(str::trim).collect();
    SUBPROTOCOLS.into_iter().find(|p| offered.contains(p))
}

/// One channel the server advertises: a topic the recorder writes.
#[derive(Debug, Clone, PartialEq)]
pub struct Channel {
    /// The channel id (the recorder's channel index).
    pub id: u32,
    pub topic: String,
    /// `pkg/msg/Name`.
    pub schema_name: String,
    /// The ros2msg definition with its dependencies.
    pub schema: String,
    /// Transient-local on DDS: a viewer that subscribes late gets the last message at once.
    pub latched: bool,
}

impl Channel {
    /// Channel `id` for `topic`.
    pub fn of(id: u32, topic: &Topic) -> Self {
        Channel {
            id,
            topic: topic.name.to_string(),
            schema_name: (topic.ros_type)(),
            schema: topic.definition.to_string(),
            latched: topic.qos.transient_local,
        }
    }
}

/// `serverInfo`: who this is, and that it sends the time (simulated time, here).
pub fn server_info(name: &str, session_id: &str) -> String {
    json!({
        "op": "serverInfo",
        "name": name,
        "capabilities": ["time"],
        "supportedEncodings": [],
        "metadata": {"ridematch": env!("CARGO_PKG_VERSION"), "time": "simulated (seconds since the episode start)"},
        "sessionId": session_id,
    })
    .to_string()
}

/// `advertise` of `channels`.
pub fn advertise(channels: &[Channel]) -> String {
    let channels: Vec<_> = channels
        .iter()
        .map(|c| {
            json!({
                "id": c.id,
                "topic": c.topic,
                "encoding": "cdr",
                "schemaName": c.schema_name,
                "schema": c.schema,
                "schemaEncoding": "ros2msg",
            })
        })
        .collect();
    json!({"op": "advertise", "channels": channels}).to_string()
}

/// How serious a `status` is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Level {
    Info = 0,
    Warning = 1,
    Error = 2,
}

/// `status`: a line for the viewer to show; a later status with the same `id` replaces it.
pub fn status(level: Level, message: &str, id: &str) -> String {
    json!({"op": "status", "level": level as u8, "message": message, "id": id}).to_string()
}

/// Binary message data: one message of a subscription, at `log_time_ns`.
pub fn message_data(subscription: u32, log_time_ns: u64, payload: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(13 + payload.len());
    out.push(OP_MESSAGE_DATA);
    out.extend_from_slice(&subscription.to_le_bytes());
    out.extend_from_slice(&log_time_ns.to_le_bytes());
    out.extend_from_slice(payload);
    out
}

/// Binary time: the server's clock is now at `ns`.
pub fn time(ns: u64) -> Vec<u8> {
    let mut out = Vec::with_capacity(9);
    out.push(OP_TIME);
    out.extend_from_slice(&ns.to_le_bytes());
    out
}

/// A viewer's JSON request.
#[derive(Deserialize)]
#[serde(tag = "op", rename_all = "camelCase")]
enum Request {
    Subscribe {
        subscriptions: Vec<Subscribe>,
    },
    Unsubscribe {
        #[serde(rename = "subscriptionIds")]
        subscription_ids: Vec<u32>,
    },
}

#[derive(Deserialize)]
struct Subscribe {
    id: u32,
    #[serde(rename = "channelId")]
    channel_id: u32,
}

/// What a viewer's request changed, for the server to act on.
#[derive(Debug, Clone, PartialEq)]
pub enum Answer {
    /// Channel `channel` now goes to the viewer as subscription `subscription` (a latched
    /// channel's last message is due now).
    Subscribed { channel: u32, subscription: u32 },
    /// These subscriptions ended: frames of theirs still waiting are not sent.
    Unsubscribed(Vec<u32>),
    /// A request that was refused or not understood: tell the viewer (a warning status).
    Refused(String),
}

/// What one viewer subscribed to: channel → subscription id.
#[derive(Debug, Default)]
pub struct Subscriptions {
    by_channel: HashMap<u32, u32>,
}

impl Subscriptions {
    /// The subscription that carries `channel` to this viewer.
    pub fn of_channel(&self, channel: u32) -> Option<u32> {
        self.by_channel.get(&channel).copied()
    }

    /// One subscription of a `subscribe` request.
    fn subscribe(&mut self, s: Subscribe, channels: &[Channel]) -> Answer {
        if !channels.iter().any(|c| c.id == s.channel_id) {
            return Answer::Refused(format!("no channel {} is advertised", s.channel_id));
        }
        if self
            .by_channel
            .iter()
            .any(|(&channel, &id)| id == s.id && channel != s.channel_id)
        {
            return Answer::Refused(format!("subscription id {} is in use", s.id));
        }
        // Subscribing again to a channel (as a client does after a new `serverInfo`) moves it
        // to the new id.
        self.by_channel.insert(s.channel_id, s.id);
        Answer::Subscribed {
            channel: s.channel_id,
            subscription: s.id,
        }
    }

    /// Takes a viewer's text message; `channels` are the advertised ones. A bad request changes
    /// nothing and is answered, never fatal.
    pub fn on_text(&mut self, text: &str, channels: &[Channel]) -> Vec<Answer> {
        let request = match serde_json::from_str::<Request>(text) {
            Ok(r) => r,
            Err(e) => {
                let op = serde_json::from_str::<serde_json::Value>(text)
                    .ok()
                    .and_then(|v| v.get("op").and_then(|o| o.as_str()).map(String::from));
                return vec![Answer::Refused(match op {
                    Some(op) if !matches!(op.as_str(), "subscribe" | "unsubscribe") => {
                        format!("`{op}` is not offered: this server only streams the recording")
                    }
                    _ => format!("a request that is not understood ({e})"),
                })];
            }
        };
        let mut out = Vec::new();
        match request {
            Request::Subscribe { subscriptions } => {
                for s in subscriptions {
                    out.push(self.subscribe(s, channels));
                }
            }
            Request::Unsubscribe { subscription_ids } => {
                let before = self.by_channel.len();
                self.by_channel
                    .retain(|_, id| !subscription_ids.contains(id));
                if self.by_channel.len() < before {
                    out.push(Answer::Unsubscribed(subscription_ids));
                }
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::protocol::topics;

    fn channels() -> Vec<Channel> {
        vec![
            Channel::of(0, &topics::EPISODE),
            Channel::of(8, &topics::MAP),
        ]
    }

    #[test]
    fn the_sdk_subprotocol_is_preferred_and_the_older_name_accepted() {
        assert_eq!(
            choose_subprotocol("foxglove.websocket.v1, foxglove.sdk.v1"),
            Some("foxglove.sdk.v1")
        );
        assert_eq!(
            choose_subprotocol("foxglove.websocket.v1"),
            Some("foxglove.websocket.v1")
        );
        assert_eq!(choose_subprotocol("chat"), None);
    }

    #[test]
    fn channels_carry_the_bags_schema_and_latching() {
        let c = channels();
        assert!(c[0].latched, "the episode is latched");
        assert!(!c[1].latched);
        assert_eq!(c[1].schema_name, "foxglove_msgs/msg/GeoJSON");
        let ad: serde_json::Value = serde_json::from_str(&advertise(&c)).unwrap();
        assert_eq!(ad["op"], "advertise");
        assert_eq!(ad["channels"][1]["id"], 8);
        assert_eq!(ad["channels"][1]["encoding"], "cdr");
        assert_eq!(ad["channels"][1]["schemaEncoding"], "ros2msg");
        assert_eq!(ad["channels"][1]["schema"], topics::MAP.definition);
    }

    #[test]
    fn binary_frames_are_opcode_then_little_endian_fields() {
        assert_eq!(
            message_data(7, 0x0102, b"ab"),
            [1, 7, 0, 0, 0, 2, 1, 0, 0, 0, 0, 0, 0, b'a', b'b']
        );
        assert_eq!(time(5), [2, 5, 0, 0, 0, 0, 0, 0, 0]);
    }

    #[test]
    fn a_viewer_subscribes_and_unsubscribes_and_bad_requests_change_nothing() {
        let c = channels();
        let mut s = Subscriptions::default();
        let a = s.on_text(
            r#"{"op":"subscribe","subscriptions":[{"id":3,"channelId":8},{"id":4,"channelId":99}]}"#,
            &c,
        );
        assert_eq!(
            a[0],
            Answer::Subscribed {
                channel: 8,
                subscription: 3
            }
        );
        assert!(matches!(&a[1], Answer::Refused(m) if m.contains("99")));
        assert_eq!(s.of_channel(8), Some(3));
        // The same id for another channel: refused; the same channel under a new id: moved.
        let a = s.on_text(
            r#"{"op":"subscribe","subscriptions":[{"id":3,"channelId":0}]}"#,
            &c,
        );
        assert!(matches!(&a[0], Answer::Refused(m) if m.contains("in use")));
        s.on_text(
            r#"{"op":"subscribe","subscriptions":[{"id":5,"channelId":8}]}"#,
            &c,
        );
        assert_eq!(s.of_channel(8), Some(5));
        s.on_text(
            r#"{"op":"subscribe","subscriptions":[{"id":3,"channelId":8}]}"#,
            &c,
        );
        for bad in [
            "not json",
            r#"{"op":"advertise","channels":[]}"#,
            r#"{"op":"subscribe"}"#,
        ] {
            let a = s.on_text(bad, &c);
            assert!(matches!(&a[..], [Answer::Refused(_)]), "{bad}: {a:?}");
        }
        assert!(
            matches!(&s.on_text(r#"{"op":"getParameters","parameterNames":[]}"#, &c)[0],
            Answer::Refused(m) if m.contains("not offered"))
        );
        assert_eq!(s.of_channel(8), Some(3));
        assert_eq!(
            s.on_text(r#"{"op":"unsubscribe","subscriptionIds":[3]}"#, &c),
            [Answer::Unsubscribed(vec![3])]
        );
        assert_eq!(s.of_channel(8), None);
    }
}
