//! What the daemon tells its peers about itself: the ROS 2 graph tokens of its `ros2`
//! streams (one node per ROS domain, a subscription and a publisher per stream, in rmw_zenoh's
//! format, [`ros2_graph`]), the GIDs its ROS publishers stamp on their samples, and the
//! `<admin_prefix>/<node>/serves/<output key>` tokens that say which daemon serves which
//! output — checked at start so that two daemons never serve the same output.

use crate::config::{DaemonConfig, WireEncoding};
use gpcd_core::error::{Error, Result};
use gpcd_core::io::frame::ros2_graph::{self, Endpoint, EntityKind, GraphNode};
use std::time::Duration;

/// What one stream adds to the graph.
pub(crate) struct StreamGraph {
    /// The token of the stream's ROS subscription (declared while intake runs).
    pub sub_token: Option<String>,
    /// The token of the stream's ROS publisher.
    pub pub_token: Option<String>,
    /// The GID of the stream's publisher, for rmw_zenoh attachments: derived from its
    /// publisher token as rmw_zenoh does (zeros for native streams, which attach nothing).
    pub gid: [u8; 16],
    /// A second input key: the CPU buffer channel of Rolling/Lyrical publishers.
    pub buffer_input: Option<String>,
}

/// Every token the daemon declares besides its admin token, and the per-stream parts.
pub(crate) struct GraphPlan {
    /// The ROS node tokens, one per domain used by a ros2 stream (graph on).
    pub node_tokens: Vec<String>,
    /// One entry per stream, in config order.
    pub streams: Vec<StreamGraph>,
}

/// The liveliness token saying that `node_admin` (`<admin_prefix>/<node name>`) serves
/// `output_key`.
pub(crate) fn serves_token(node_admin: &str, output_key: &str) -> String {
    format!("{node_admin}/serves/{output_key}")
}

/// Plans the graph of `cfg` on the session `zid`. Entity ids: the node of each domain is 0,
/// stream `i` has its subscription at `2i + 1` and its publisher at `2i + 2`.
pub(crate) fn plan(cfg: &DaemonConfig, zid: &str) -> Result<GraphPlan> {
    let ros = &cfg.ros;
    let node_name = ros.resolved_node_name(&cfg.node.name);
    let mut nodes: Vec<GraphNode> = Vec::new();
    let mut streams = Vec::with_capacity(cfg.streams.len());
    for (i, s) in cfg.streams.iter().enumerate() {
        if s.encoding != WireEncoding::Ros2 {
            streams.push(StreamGraph {
                sub_token: None,
                pub_token: None,
                gid: [0; 16],
                buffer_input: None,
            });
            continue;
        }
        let domain = s.domain();
        let node = match nodes.iter().find(|n| n.domain == domain) {
            Some(n) => n.clone(),
            None => {
                let n = GraphNode::new(domain, zid, 0, &ros.enclave, &ros.namespace, &node_name)?;
                nodes.push(n.clone());
                n
            }
        };
        let (input, output) = s.topic_keys()?;
        let id = u32::try_from(2 * i + 1)
            .map_err(|_| Error::invalid("stream", "too many streams for entity ids"))?;
        let sub = Endpoint {
            kind: EntityKind::Subscription,
            entity_id: id,
            // The subscription takes any hash; its token names the configured one.
            key: input.clone().with_hash(s.type_hash()),
            qos: s.qos(),
            cpu_buffers: ros.buffer_endpoints,
        };
        let publ = Endpoint {
            kind: EntityKind::Publisher,
            entity_id: id + 1,
            key: output,
            qos: s.qos(),
            cpu_buffers: false,
        };
        let pub_token = node.endpoint_token(&publ)?;
        let on = ros.graph;
        streams.push(StreamGraph {
            sub_token: on.then(|| node.endpoint_token(&sub)).transpose()?,
            gid: ros2_graph::gid(&pub_token),
            pub_token: on.then_some(pub_token),
            buffer_input: (on && ros.buffer_endpoints)
                .then(|| ros2_graph::cpu_buffer_key(&input.subscribe_expr())),
        });
    }
    let node_tokens = if ros.graph {
        nodes.iter().map(GraphNode::token).collect()
    } else {
        Vec::new()
    };
    Ok(GraphPlan {
        node_tokens,
        streams,
    })
}

/// Fails when another gpcd node already serves one of `outputs` (its serves token is alive):
/// each output belongs to one daemon. A token under this node's own name (a previous run of
/// it whose session has not timed out yet) only warns.
pub(crate) async fn check_outputs_free(
    session: &zenoh::Session,
    admin_prefix: &str,
    node: &str,
    outputs: &[String],
) -> Result<()> {
    let replies = session
        .liveliness()
        .get(format!("{admin_prefix}/*/serves/**"))
        .timeout(Duration::from_secs(2))
        .await
        .map_err(|e| Error::Zenoh(format!("serves query: {e}")))?;
    let head = format!("{admin_prefix}/");
    while let Ok(r) = replies.recv_async().await {
        let Ok(sample) = r.result() else { continue };
        let key = sample.key_expr().as_str();
        let Some((owner, served)) = key
            .strip_prefix(&head)
            .and_then(|rest| rest.split_once("/serves/"))
        else {
            continue;
        };
        if !outputs.iter().any(|o| o == served) {
            continue;
        }
        if owner == node {
            tracing::warn!(
                output = served,
                "a token of this node name still serves the output (an earlier run?)"
            );
        } else {
            return Err(Error::invalid(
                format!("stream output {served}"),
                format!(
                    "already served by gpcd node {owner:?} ({key}); each output belongs to one daemon"
                ),
            ));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::StreamConfig;

    #[test]
    fn plans_one_node_per_domain_and_tokens_only_for_ros_streams() {
        let zid = "a1b2c3";
        let mut c = DaemonConfig {
            streams: vec![
                StreamConfig::native("n", "lidar/raw", "lidar/out"),
                StreamConfig::ros2("a", "/a_raw", "/a_out"),
                StreamConfig {
                    ros_domain: Some(3),
                    ..StreamConfig::ros2("b", "/b_raw", "/b_out")
                },
            ],
            ..DaemonConfig::default()
        };
        c.node.name = "box-1".into();
        let p = plan(&c, zid).unwrap();
        assert_eq!(
            p.node_tokens,
            vec![
                "@ros2_lv/0/a1b2c3/0/0/NN/%/%/box_1".to_string(),
                "@ros2_lv/3/a1b2c3/0/0/NN/%/%/box_1".to_string()
            ]
        );
        let n = &p.streams[0];
        assert!(n.sub_token.is_none() && n.pub_token.is_none() && n.buffer_input.is_none());
        let a = &p.streams[1];
        let sub = a.sub_token.as_deref().unwrap();
        assert!(
            sub.starts_with("@ros2_lv/0/a1b2c3/0/3/MS/%/%/box_1/%a_raw/"),
            "{sub}"
        );
        assert!(sub.ends_with("/2::,5:,:,:,,/backends:cpu:"), "{sub}");
        let publ = a.pub_token.as_deref().unwrap();
        assert!(
            publ.starts_with("@ros2_lv/0/a1b2c3/0/4/MP/%/%/box_1/%a_out/"),
            "{publ}"
        );
        assert_eq!(a.gid, ros2_graph::gid(publ));
        assert_eq!(
            a.buffer_input.as_deref(),
            Some("0/a_raw/sensor_msgs::msg::dds_::PointCloud2_/*/_buf_cpu")
        );
        assert!(
            p.streams[2]
                .pub_token
                .as_deref()
                .unwrap()
                .starts_with("@ros2_lv/3/")
        );

        // Graph off: nothing declared, the GIDs stay; no buffer endpoints: plain tokens.
        c.ros.graph = false;
        let off = plan(&c, zid).unwrap();
        assert!(off.node_tokens.is_empty());
        assert!(
            off.streams
                .iter()
                .all(|s| s.sub_token.is_none() && s.buffer_input.is_none())
        );
        assert_eq!(off.streams[1].gid, a.gid);
        c.ros.graph = true;
        c.ros.buffer_endpoints = false;
        let plain = plan(&c, zid).unwrap();
        assert!(
            plain.streams[1]
                .sub_token
                .as_deref()
                .unwrap()
                .ends_with("/2::,5:,:,:,,")
        );
        assert!(plain.streams[1].buffer_input.is_none());
        assert_eq!(
            serves_token("gpcd/node/box-1", "lidar/out"),
            "gpcd/node/box-1/serves/lidar/out"
        );
    }
}
