//! DDS Security documents, SROS2 style, written from the topic table: one governance document for
//! the domain and, per node, a permissions grant that allows exactly the topics [`crate::protocol::topics`]
//! says the node publishes and reads (plus what every ROS 2 node uses: `/rosout`, `/clock`,
//! parameter events, its own parameter services, `ros_discovery_info`), everything else denied.
//! `launch_scripts/keystore.sh` makes the certificate authorities and identities with openssl,
//! has `ridematch security-documents` write these files and signs them.
//!
//! One source of truth: a node whose row in the topic table is wrong cannot talk under security.

use crate::protocol::topics::{self, Topic};

/// The nodes that get an identity (each its own enclave in the keystore).
pub use crate::protocol::topics::NODES;

/// The files of one enclave (SROS2's names, which rustdds reads).
pub const ENCLAVE_FILES: [&str; 6] = [
    "identity_ca.cert.pem",
    "cert.pem",
    "key.pem",
    "permissions_ca.cert.pem",
    "governance.p7s",
    "permissions.p7s",
];

/// Lowest and highest DDS domain id the documents cover (ROS 2 uses 0–232).
pub const DOMAINS: (u16, u16) = (0, 232);

/// The certificate subject of a node's identity, as the permissions grant names it.
pub fn subject(node: &str) -> String {
    format!("CN=ridematch_{node},O=ridematch")
}

/// The DDS topic name of a ROS 2 topic in the root namespace (`/a/b` → `rt/a/b`).
pub fn dds_topic(ros_name: &str) -> String {
    format!("rt{ros_name}")
}

/// DDS topics `node` may publish and subscribe (sorted), from the topic table, minus `deny`.
pub fn node_topics(node: &str, deny: &[String]) -> (Vec<String>, Vec<String>) {
    let mut publish = vec![
        "rt/rosout".to_string(),
        "rt/parameter_events".into(),
        "ros_discovery_info".into(),
        format!("rr/{node}/*"),
        // The lifecycle's transition events (its services are under rq/ and rr/ like the
        // parameter services).
        format!("rt/{node}/transition_event"),
    ];
    // Every node's spinner reads /clock (use_sim_time).
    let mut subscribe = vec![
        "rt/clock".to_string(),
        "rt/parameter_events".into(),
        "ros_discovery_info".into(),
        format!("rq/{node}/*"),
    ];
    for t in topics::ALL {
        let t: &Topic = t;
        if t.published_by(node) {
            publish.push(dds_topic(t.name));
        }
        if t.read_by(node) {
            subscribe.push(dds_topic(t.name));
        }
    }
    let (request, reply) = (
        format!("rq{}Request", topics::MATCH_BATCH_SERVICE),
        format!("rr{}Reply", topics::MATCH_BATCH_SERVICE),
    );
    match node {
        "matcher" => {
            subscribe.push(request);
            publish.push(reply);
        }
        "match_maker" => {
            publish.push(request);
            subscribe.push(reply);
        }
        _ => {}
    }
    let keep = |v: &mut Vec<String>| {
        v.retain(|t| !deny.contains(t));
        v.sort();
        v.dedup();
    };
    keep(&mut publish);
    keep(&mut subscribe);
    (publish, subscribe)
}

/// The governance document: only authenticated participants join; discovery and liveliness are
/// encrypted, RTPS messages signed, and every topic's data and metadata encrypted, with read and
/// write access control on (the protection SROS2's default governance uses).
pub fn governance_xml() -> String {
    format!(
        r#"<?xml version="1.0" encoding="UTF-8"?>
<dds xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:noNamespaceSchemaLocation="http://www.omg.org/spec/DDS-SECURITY/20170901/omg_shared_ca_governance.xsd">
  <domain_access_rules>
    <domain_rule>
      <domains>
        <id_range><min>{}</min><max>{}</max></id_range>
      </domains>
      <allow_unauthenticated_participants>false</allow_unauthenticated_participants>
      <enable_join_access_control>true</enable_join_access_control>
      <discovery_protection_kind>ENCRYPT</discovery_protection_kind>
      <liveliness_protection_kind>ENCRYPT</liveliness_protection_kind>
      <rtps_protection_kind>SIGN</rtps_protection_kind>
      <topic_access_rules>
        <topic_rule>
          <topic_expression>*</topic_expression>
          <enable_discovery_protection>true</enable_discovery_protection>
          <enable_liveliness_protection>true</enable_liveliness_protection>
          <enable_read_access_control>true</enable_read_access_control>
          <enable_write_access_control>true</enable_write_access_control>
          <metadata_protection_kind>ENCRYPT</metadata_protection_kind>
          <data_protection_kind>ENCRYPT</data_protection_kind>
        </topic_rule>
      </topic_access_rules>
    </domain_rule>
  </domain_access_rules>
</dds>
"#,
        DOMAINS.0, DOMAINS.1
    )
}

/// The permissions document of `node`: one grant for its subject, valid from `not_before` to
/// `not_after` (`YYYY-MM-DDThh:mm:ss`), default DENY.
pub fn permissions_xml(node: &str, deny: &[String], not_before: &str, not_after: &str) -> String {
    let (publish, subscribe) = node_topics(node, deny);
    let list = |v: &[String]| {
        v.iter()
            .map(|t| format!("            <topic>{t}</topic>\n"))
            .collect::<String>()
    };
    format!(
        r#"<?xml version="1.0" encoding="UTF-8"?>
<dds xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:noNamespaceSchemaLocation="http://www.omg.org/spec/DDS-Security/20170901/omg_shared_ca_permissions.xsd">
  <permissions>
    <grant name="ridematch_{node}">
      <subject_name>{subject}</subject_name>
      <validity>
        <not_before>{not_before}</not_before>
        <not_after>{not_after}</not_after>
      </validity>
      <allow_rule>
        <domains>
          <id_range><min>{min}</min><max>{max}</max></id_range>
        </domains>
        <publish>
          <topics>
{publish}          </topics>
        </publish>
        <subscribe>
          <topics>
{subscribe}          </topics>
        </subscribe>
      </allow_rule>
      <default>DENY</default>
    </grant>
  </permissions>
</dds>
"#,
        subject = subject(node),
        min = DOMAINS.0,
        max = DOMAINS.1,
        publish = list(&publish),
        subscribe = list(&subscribe),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_node_may_use_exactly_its_topics_from_the_table() {
        let (publish, subscribe) = node_topics("match_maker", &[]);
        for t in [
            "rt/match/decisions",
            "rt/match/assignments",
            "rt/ridematch/progress",
            "rt/ridematch/counters",
            "rq/match/match_batchRequest",
        ] {
            assert!(publish.contains(&t.to_string()), "{t}: {publish:?}");
        }
        assert!(!publish.contains(&"rt/ride/requests".to_string()));
        for t in [
            "rt/ride/requests",
            "rt/ride/tick",
            "rr/match/match_batchReply",
        ] {
            assert!(subscribe.contains(&t.to_string()), "{t}: {subscribe:?}");
        }
        let (world, _) = node_topics("demand_generator", &[]);
        assert!(world.contains(&"rt/ride/requests".to_string()));
        assert!(!world.contains(&"rt/match/assignments".to_string()));
        let (matcher, matcher_reads) = node_topics("matcher", &[]);
        assert!(matcher.contains(&"rr/match/match_batchReply".to_string()));
        assert!(matcher_reads.contains(&"rq/match/match_batchRequest".to_string()));
        // A denied topic is left out.
        let (denied, _) = node_topics("match_maker", &["rt/match/assignments".to_string()]);
        assert!(!denied.contains(&"rt/match/assignments".to_string()));
        let xml = permissions_xml(
            "recorder",
            &[],
            "2026-01-01T00:00:00",
            "2036-01-01T00:00:00",
        );
        assert!(xml.contains("<subject_name>CN=ridematch_recorder,O=ridematch</subject_name>"));
        assert!(
            xml.contains("<topic>rt/ride/tick</topic>") && xml.contains("<default>DENY</default>")
        );
        assert!(governance_xml().contains("<allow_unauthenticated_participants>false"));
    }
}
