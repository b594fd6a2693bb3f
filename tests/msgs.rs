//! The message layer: generated types ↔ interface files, CDR bytes, the topic table in docs/ROS.md (tests/docs.rs).

use ridematch::protocol::msgs::{
    builtin_interfaces::Time, cdr_decode, cdr_encode, ridematch_msgs as rm, RosMessage,
};
use std::path::Path;

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

#[test]
fn cmakelists_lists_exactly_the_interface_files() {
    let cmake = std::fs::read_to_string(root().join("msg/CMakeLists.txt")).unwrap();
    let mut listed: Vec<String> = cmake
        .lines()
        .map(str::trim)
        .filter(|l| l.starts_with("\"msg/") || l.starts_with("\"srv/"))
        .map(|l| l.trim_matches('"').to_string())
        .collect();
    let mut files = Vec::new();
    for dir in ["msg", "srv"] {
        for e in std::fs::read_dir(root().join("msg").join(dir)).unwrap() {
            files.push(format!(
                "{dir}/{}",
                e.unwrap().file_name().to_string_lossy()
            ));
        }
    }
    listed.sort();
    files.sort();
    assert_eq!(listed, files);
}

#[test]
fn generated_fields_follow_the_msg_file_order() {
    let text = std::fs::read_to_string(root().join("msg/msg/RideRequest.msg")).unwrap();
    let fields: Vec<&str> = text
        .lines()
        .map(|l| l.split('#').next().unwrap().trim())
        .filter(|l| !l.is_empty() && !l.contains('='))
        .map(|l| l.split_whitespace().nth(1).unwrap())
        .collect();
    assert_eq!(fields, rm::RideRequest::FIELDS);
    assert_eq!(
        rm::RideRequest::ros_type(),
        "ridematch_msgs/msg/RideRequest"
    );
    assert_eq!(
        rm::RideRequest::dds_type(),
        "ridematch_msgs::msg::dds_::RideRequest_"
    );
    assert_eq!(
        rm::MatchBatchRequest::ros_type(),
        "ridematch_msgs/srv/MatchBatch_Request"
    );
    assert_eq!(rm::DriverState::OFFLINE, 3);
}

#[test]
fn schemas_embed_their_dependencies_once() {
    let def = rm::MatchBatchRequest::DEFINITION;
    for dep in [
        "MSG: ridematch_msgs/RideRequest",
        "MSG: ridematch_msgs/DriverState",
        "MSG: builtin_interfaces/Time",
    ] {
        assert_eq!(def.matches(dep).count(), 1, "{dep} in\n{def}");
    }
    assert!(def.contains(&"=".repeat(80)));
}

#[test]
fn cdr_bytes_are_the_ros2_wire_format() {
    let m = rm::Progress {
        stamp: Time { sec: 7, nanosec: 0 },
        node: "/r".into(),
        role: rm::Progress::ROLE_RECORDER,
        kind: rm::Progress::HOLDS,
        episode: 0x0102_0304_0506_0708,
        tick: 7,
    };
    let bytes = cdr_encode(&m).unwrap();
    // header, sec i32, nanosec u32, string (u32 length incl. NUL, bytes, NUL), role u8, kind u8,
    // pad to 8 (alignment counts from after the header), episode u64, tick u32
    let expected: Vec<u8> = [
        vec![0, 1, 0, 0],
        7i32.to_le_bytes().to_vec(),
        0u32.to_le_bytes().to_vec(),
        3u32.to_le_bytes().to_vec(),
        b"/r\0".to_vec(),
        vec![1, 1],
        vec![0; 7],
        0x0102_0304_0506_0708u64.to_le_bytes().to_vec(),
        7u32.to_le_bytes().to_vec(),
    ]
    .concat();
    assert_eq!(bytes, expected);
    assert_eq!(cdr_decode::<rm::Progress>(&bytes).unwrap(), m);
    assert!(
        cdr_decode::<rm::Progress>(&bytes[..9]).is_err(),
        "a truncated sample is an error, not a panic"
    );
    assert!(cdr_decode::<rm::Progress>(&[1, 2]).is_err());
}

/// The RIHS01 hashes of the standard types are the ones ROS 2 Jazzy publishes for them (values
/// from the Jazzy type store of `rosbags`; rosidl gives the same), so our hashing of our own types
/// follows the same rules. The ROS tests check every recorded type against rosbags' hashing too.
#[test]
fn type_hashes_of_standard_types_are_jazzys() {
    use ridematch::protocol::msgs::rosgraph_msgs;
    assert_eq!(
        Time::TYPE_HASH,
        "RIHS01_b106235e25a4c5ed35098aa0a61a3ee9c9b18d197f398b0e4206cea9acf9c197"
    );
    assert_eq!(
        rosgraph_msgs::Clock::TYPE_HASH,
        "RIHS01_692f7a66e93a3c83e71765d033b60349ba68023a8c689a79e48078bcb5c58564"
    );
    // Every type has its own hash.
    let mut hashes: Vec<&str> = ridematch::protocol::topics::RECORDED
        .iter()
        .map(|t| t.type_hash)
        .collect();
    hashes.sort();
    hashes.dedup();
    assert_eq!(hashes.len(), ridematch::protocol::topics::RECORDED.len());
}

/// The shipped Foxglove layout only names topics and fields that exist, and its Map panel has a
/// GeoJSON topic (Foxglove's `foxglove_msgs/msg/GeoJSON`, one `string geojson`) to show.
#[test]
fn the_foxglove_layout_names_real_topics_and_fields() {
    let text = std::fs::read_to_string(root().join("docs/foxglove/ridematch-layout.json")).unwrap();
    let layout: serde_json::Value = serde_json::from_str(&text).unwrap();
    let mut paths = 0;
    let topic = |id: &str, topic: &str| {
        ridematch::protocol::topics::ALL
            .iter()
            .find(|t| t.name == topic)
            .unwrap_or_else(|| panic!("{id}: unknown topic {topic}"))
    };
    for (id, panel) in layout["configById"].as_object().unwrap() {
        for p in panel["paths"].as_array().into_iter().flatten() {
            let value = p["value"].as_str().unwrap();
            let (name, field) = value.split_once('.').unwrap();
            assert!(
                topic(id, name).fields.contains(&field),
                "{id}: {name} has no field {field}"
            );
            paths += 1;
        }
        // A Raw Messages panel names a whole topic.
        if let Some(name) = panel["topicPath"].as_str() {
            topic(id, name);
        }
    }
    assert!(paths >= 8);
    assert!(layout["configById"]["RawMessages!stats"].is_object());
    assert!(layout["configById"]["map!ridematch"].is_object());
    let map = &ridematch::protocol::topics::MAP;
    assert_eq!((map.ros_type)(), "foxglove_msgs/msg/GeoJSON");
    assert_eq!(map.fields, ["geojson"]);
}

#[test]
fn msg_bounds_are_the_limits_the_code_enforces_and_over_long_fields_are_caught() {
    use ridematch::protocol::msgs::RosMessage;
    // One source of truth per limit: the .msg bound is the constant the code checks.
    let side = ridematch::sim::batch::MAX_BATCH_SIDE;
    let srv = rm::MatchBatchRequest::DEFINITION;
    assert!(
        srv.contains(&format!("RideRequest[<={side}] requests")),
        "{srv}"
    );
    assert!(
        srv.contains(&format!("DriverState[<={side}] drivers")),
        "{srv}"
    );
    assert!(
        rm::MatchBatchResponse::DEFINITION.contains(&format!("Assignment[<={side}] assignments"))
    );
    assert!(rm::Assignments::DEFINITION.contains(&format!("Assignment[<={side}] assignments")));
    assert!(rm::Episode::DEFINITION.contains(&format!(
        "string<={} run_id",
        ridematch::protocol::wire::MAX_RUN_ID_LEN
    )));
    #[cfg(feature = "ros")]
    assert!(rm::MatchBatchResponse::DEFINITION.contains(&format!(
        "string<={} error",
        ridematch::ros::matcher::MAX_ERROR_LEN
    )));
    // The generated checks catch each kind: a long string, a long sequence, one nested inside.
    let ok = rm::Episode {
        run_id: "a".repeat(64),
        ..Default::default()
    };
    assert_eq!(ok.check_bounds(), Ok(()));
    let long_id = rm::Episode {
        run_id: "a".repeat(65),
        ..Default::default()
    };
    assert!(long_id.check_bounds().unwrap_err().contains("run_id"));
    let shock = rm::DemandShock {
        zones: vec![1; 264],
        ..Default::default()
    };
    let nested = rm::Episode {
        shocks: vec![shock],
        ..Default::default()
    };
    assert!(nested
        .check_bounds()
        .unwrap_err()
        .contains("shocks: zones has 264"));
    let big = rm::Assignments {
        assignments: vec![rm::Assignment::default(); ridematch::sim::batch::MAX_BATCH_SIDE + 1],
        ..Default::default()
    };
    assert!(big.check_bounds().is_err());
    let names = rm::NodeCounters {
        names: vec!["x".repeat(65)],
        ..Default::default()
    };
    assert!(names.check_bounds().unwrap_err().contains("names"));
}
