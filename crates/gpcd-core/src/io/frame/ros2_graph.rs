//! The ROS 2 graph as rmw_zenoh announces it: the liveliness tokens of a node and of its
//! publishers and subscriptions, the QoS string inside them, the 16-byte GIDs derived from
//! them, and the CPU buffer channel of buffer-aware topics.
//!
//! ROS tools (`ros2 node list`, `ros2 topic list/info/echo`, rviz2, rosbag2) learn the graph
//! only from these tokens: an entity without one is invisible, and on Rolling/Lyrical a
//! publisher of a message with `uint8[]` fields (PointCloud2) sends nothing to a
//! subscription it has not discovered this way.
//!
//! ## Token layout
//! ```text
//! @ros2_lv/<domain>/<zid>/<nid>/<id>/NN/<enclave>/<namespace>/<node>
//! @ros2_lv/<domain>/<zid>/<nid>/<id>/MP|MS/<enclave>/<namespace>/<node>/<topic>/<type>/<hash>/<qos>[/backends:…]
//! ```
//! `zid` is the zenoh session id as zenoh prints it, `nid` the node's id within the session
//! (a node token has `id = nid`), `id` the entity's. Names are "mangled": every `/` becomes
//! `%`, so the root namespace and the default enclave are both `%` and `/lidar/points` is
//! `%lidar%points`. `type` is the DDS type name (`sensor_msgs::msg::dds_::PointCloud2_`),
//! `hash` the RIHS01 type hash (or `TypeHashNotSupported` on Humble). `qos` is
//! `R:D:H,depth:dl_s,dl_ns:ls_s,ls_ns:lv,lv_s,lv_ns` with rmw's enum values (reliability
//! 1 reliable / 2 best effort; durability 1 transient local / 2 volatile; history 1 keep last
//! / 2 keep all), each field left empty where it equals rmw_zenoh's default (reliable,
//! volatile, keep last, depth 42, infinite deadline / lifespan / lease, automatic liveliness)
//! ([`Qos::key_string`]).
//!
//! ## GID
//! XXH3-128 (seed 0, default secret) of the whole token string; the GID is the low 64 bits
//! then the high 64 bits, each little-endian ([`gid`]). rmw_zenoh puts the publisher's GID in
//! every sample's attachment and shows it in `ros2 topic info -v`.
//!
//! ## Buffer-aware topics (Rolling, Lyrical)
//! A publisher of a type with buffer fields (`uint8[]`, …) publishes only once it has
//! discovered subscriptions through their tokens: while every matched subscription is
//! buffer-aware it writes to each one's channel — for a subscription announcing CPU memory
//! only (`/backends:cpu:` after the QoS) the shared `<data key>/_buf_cpu`
//! ([`cpu_buffer_key`]) — and it falls back to the plain data key when any matched
//! subscription is not buffer-aware. Older distros ignore the extra token part.
//!
//! ## Sources
//! Read from ros2/rmw_zenoh (our own code; nothing copied):
//! - branch `rolling` at `bfc065f8c80cc3bc4d1963dc44ac5a472460903a` (2024-10-16; the layout
//!   taken for Jazzy and Kilted, whose branches were not read):
//!   `rmw_zenoh_cpp/src/detail/liveliness_utils.cpp` (layout,
//!   mangling, `qos_to_keyexpr`, GID), `qos.cpp` (the defaults left out of the QoS string),
//!   `simplified_xxhash3.cpp` (reference XXH3-128) and `docs/design.md`;
//! - the buffer endpoints of ros2/rmw_zenoh#930 (merged 2026; rmw_zenoh_cpp ≥ 0.10.5 on
//!   Lyrical and Rolling): `buffer_endpoint_helpers.hpp` at
//!   `b07365b8159597b97b46b941d2e98ec91507f18f` (`make_cpu_group_key`),
//!   `rmw_publisher_data.cpp` (`publish`, `publish_buffer_aware`, `on_subscriber_discovered`)
//!   and `rmw_subscription_data.cpp` (the `cpu` backend list, the `_buf_cpu` subscriber).

use super::ros2::TopicKey;
use crate::error::{Error, Result};

/// Key prefix of every rmw_zenoh liveliness token.
pub const ADMIN_SPACE: &str = "@ros2_lv";
/// Token part after the QoS of a buffer-aware subscription that takes CPU memory only.
pub const CPU_ONLY_BACKENDS: &str = "backends:cpu:";
/// Last chunk of the data key of the CPU buffer channel of a buffer-aware topic.
pub const CPU_BUFFER_CHUNK: &str = "_buf_cpu";

/// The kind of an entity, as its token names it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum EntityKind {
    /// `NN`, a node.
    Node,
    /// `MP`, a message publisher.
    Publisher,
    /// `MS`, a message subscription.
    Subscription,
}

impl EntityKind {
    /// The two-letter code in the token.
    pub fn code(self) -> &'static str {
        match self {
            EntityKind::Node => "NN",
            EntityKind::Publisher => "MP",
            EntityKind::Subscription => "MS",
        }
    }
}

/// QoS reliability (rmw's `rmw_qos_reliability_policy_e`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Reliability {
    /// `RELIABLE` (1), rmw_zenoh's default.
    Reliable,
    /// `BEST_EFFORT` (2), as ROS sensor-data QoS.
    BestEffort,
}

/// QoS durability (rmw's `rmw_qos_durability_policy_e`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Durability {
    /// `TRANSIENT_LOCAL` (1): late joiners get the last `depth` samples.
    TransientLocal,
    /// `VOLATILE` (2), rmw_zenoh's default.
    Volatile,
}

/// QoS history (rmw's `rmw_qos_history_policy_e`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum History {
    /// `KEEP_LAST` (1) with the profile's depth, rmw_zenoh's default.
    KeepLast,
    /// `KEEP_ALL` (2).
    KeepAll,
}

/// The QoS fields an entity's token carries. Deadline, lifespan and liveliness lease are
/// always rmw's defaults here (infinite) and liveliness is automatic.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Qos {
    /// Reliability.
    pub reliability: Reliability,
    /// Durability.
    pub durability: Durability,
    /// History kind.
    pub history: History,
    /// History depth, samples.
    pub depth: u32,
}

/// rmw_zenoh's depth for a profile that leaves it to the implementation (0), and the depth
/// its QoS string leaves out.
const RMW_ZENOH_DEFAULT_DEPTH: u32 = 42;

impl Qos {
    /// ROS 2's sensor-data profile (`rmw_qos_profile_sensor_data`): best effort, volatile,
    /// keep last 5.
    pub const SENSOR_DATA: Qos = Qos {
        reliability: Reliability::BestEffort,
        durability: Durability::Volatile,
        history: History::KeepLast,
        depth: 5,
    };

    /// ROS 2's default profile (`rmw_qos_profile_default`): reliable, volatile, keep last 10.
    pub const DEFAULT: Qos = Qos {
        reliability: Reliability::Reliable,
        durability: Durability::Volatile,
        history: History::KeepLast,
        depth: 10,
    };

    /// The QoS part of a token: `R:D:H,depth:dl_s,dl_ns:ls_s,ls_ns:lv,lv_s,lv_ns`, every field
    /// empty where it is rmw_zenoh's default (sensor data: `2::,5:,:,:,,`).
    pub fn key_string(&self) -> String {
        let reliability = match self.reliability {
            Reliability::Reliable => "",
            Reliability::BestEffort => "2",
        };
        let durability = match self.durability {
            Durability::TransientLocal => "1",
            Durability::Volatile => "",
        };
        let history = match self.history {
            History::KeepLast => "",
            History::KeepAll => "2",
        };
        let depth = match self.depth {
            // rmw_zenoh resolves depth 0 ("system default") to its default before writing.
            0 | RMW_ZENOH_DEFAULT_DEPTH => String::new(),
            d => d.to_string(),
        };
        // Deadline, lifespan and liveliness (kind, lease) are all at their defaults.
        format!("{reliability}:{durability}:{history},{depth}:,:,:,,")
    }
}

/// `/` → `%`, as rmw_zenoh writes names into tokens (a key chunk cannot hold `/`).
pub fn mangle(name: &str) -> String {
    name.replace('/', "%")
}

/// Whether `s` is one token of a ROS name: letters, digits and `_`, not starting with a digit.
fn is_ros_token(s: &str) -> bool {
    let mut c = s.chars();
    c.next()
        .is_some_and(|first| first.is_ascii_alphabetic() || first == '_')
        && c.all(|ch| ch.is_ascii_alphanumeric() || ch == '_')
}

/// Checks an absolute ROS name such as a namespace or enclave: `/` or `/a/b` of ROS tokens.
pub fn check_absolute_name(what: &str, name: &str) -> Result<()> {
    let ok = name == "/"
        || (name.starts_with('/')
            && !name.ends_with('/')
            && name[1..].split('/').all(is_ros_token));
    if ok {
        Ok(())
    } else {
        Err(Error::invalid(
            what,
            format!("{name:?} is not \"/\" or an absolute ROS name such as \"/robot/sensors\""),
        ))
    }
}

/// Checks a ROS node name: letters, digits and `_`, not starting with a digit.
pub fn check_node_name(name: &str) -> Result<()> {
    if is_ros_token(name) {
        Ok(())
    } else {
        Err(Error::invalid(
            "ROS node name",
            format!("{name:?}: use letters, digits and '_', not starting with a digit"),
        ))
    }
}

/// A valid ROS node name made from any label: characters other than letters, digits and `_`
/// become `_`, and a leading digit (or an empty label) gets a `_` in front.
pub fn node_name_from(label: &str) -> String {
    let mut out: String = label
        .chars()
        .map(|c| if c.is_ascii_alphanumeric() { c } else { '_' })
        .collect();
    if !out.starts_with(|c: char| c.is_ascii_alphabetic() || c == '_') {
        out.insert(0, '_');
    }
    out
}

/// A node in the graph: where its tokens live and what they name.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct GraphNode {
    /// ROS domain id.
    pub domain: u32,
    /// The zenoh session id, as zenoh prints it (lowercase hex).
    pub zid: String,
    /// The node's id within the session (its entities share it as `<nid>`).
    pub node_id: u32,
    /// Security enclave, `/` by default.
    pub enclave: String,
    /// Namespace, `/` or `/a/b`.
    pub namespace: String,
    /// Node name.
    pub name: String,
}

/// A publisher or subscription of a node.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Endpoint {
    /// [`EntityKind::Publisher`] or [`EntityKind::Subscription`].
    pub kind: EntityKind,
    /// The entity's id within the session (unique beside the node's).
    pub entity_id: u32,
    /// The topic's data key (its domain must be the node's).
    pub key: TopicKey,
    /// The QoS it announces.
    pub qos: Qos,
    /// A buffer-aware subscription taking CPU memory only ([`CPU_ONLY_BACKENDS`]).
    pub cpu_buffers: bool,
}

impl GraphNode {
    /// Checks the names and the session id; `zid` is taken as zenoh prints it.
    pub fn new(
        domain: u32,
        zid: &str,
        node_id: u32,
        enclave: &str,
        namespace: &str,
        name: &str,
    ) -> Result<GraphNode> {
        if zid.is_empty() || !zid.chars().all(|c| c.is_ascii_hexdigit()) {
            return Err(Error::invalid(
                "zenoh session id",
                format!("{zid:?} is not hex"),
            ));
        }
        check_absolute_name("ROS enclave", enclave)?;
        check_absolute_name("ROS namespace", namespace)?;
        check_node_name(name)?;
        Ok(GraphNode {
            domain,
            zid: zid.to_string(),
            node_id,
            enclave: enclave.to_string(),
            namespace: namespace.to_string(),
            name: name.to_string(),
        })
    }

    /// The common head `@ros2_lv/<domain>/<zid>/<nid>/<id>/<kind>/<enclave>/<ns>/<node>`.
    fn head(&self, id: u32, kind: EntityKind) -> String {
        format!(
            "{ADMIN_SPACE}/{}/{}/{}/{id}/{}/{}/{}/{}",
            self.domain,
            self.zid,
            self.node_id,
            kind.code(),
            mangle(&self.enclave),
            mangle(&self.namespace),
            mangle(&self.name)
        )
    }

    /// The node's own token (`NN`, id = node id).
    pub fn token(&self) -> String {
        self.head(self.node_id, EntityKind::Node)
    }

    /// The token of one of its publishers or subscriptions.
    pub fn endpoint_token(&self, e: &Endpoint) -> Result<String> {
        if e.kind == EntityKind::Node {
            return Err(Error::invalid(
                "ROS endpoint",
                "a node is not a publisher or subscription",
            ));
        }
        if e.key.domain != self.domain {
            return Err(Error::invalid(
                "ROS endpoint",
                format!(
                    "topic {} is in domain {}, its node in {}",
                    e.key.ros_name(),
                    e.key.domain,
                    self.domain
                ),
            ));
        }
        let mut t = format!(
            "{}/{}/{}/{}/{}",
            self.head(e.entity_id, e.kind),
            mangle(&e.key.ros_name()),
            mangle(&e.key.type_name),
            mangle(&e.key.type_hash),
            e.qos.key_string()
        );
        if e.cpu_buffers {
            t.push('/');
            t.push_str(CPU_ONLY_BACKENDS);
        }
        Ok(t)
    }
}

/// The GID rmw_zenoh derives from an entity's token: XXH3-128 of the token, low 64 bits then
/// high 64 bits, little-endian.
pub fn gid(token: &str) -> [u8; 16] {
    xxhash_rust::xxh3::xxh3_128(token.as_bytes()).to_le_bytes()
}

/// The CPU buffer channel of a buffer-aware topic: `<data key>/_buf_cpu`.
pub fn cpu_buffer_key(data_key: &str) -> String {
    format!("{data_key}/{CPU_BUFFER_CHUNK}")
}

/// The data key a sample on a CPU buffer channel belongs to (`key` itself otherwise).
pub fn data_key_of(key: &str) -> &str {
    key.strip_suffix(CPU_BUFFER_CHUNK)
        .and_then(|k| k.strip_suffix('/'))
        .unwrap_or(key)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::frame::ros2::{HUMBLE_TYPE_HASH, POINTCLOUD2_TYPE_HASH};

    const ZID: &str = "4e1c8d3b2a0f9e7d6c5b4a3928170615";
    const HASH: &str = "RIHS01_9198cabf7da3796ae6fe19c4cb3bdd3525492988c70522628af5daa124bae2b5";

    fn node() -> GraphNode {
        GraphNode::new(0, ZID, 0, "/", "/", "gpcd").unwrap()
    }

    fn endpoint(kind: EntityKind, id: u32, topic: &str, cpu_buffers: bool) -> Endpoint {
        Endpoint {
            kind,
            entity_id: id,
            key: TopicKey::pointcloud2(0, topic).unwrap(),
            qos: Qos::SENSOR_DATA,
            cpu_buffers,
        }
    }

    #[test]
    fn qos_strings_leave_out_rmw_zenoh_defaults() {
        assert_eq!(HASH, POINTCLOUD2_TYPE_HASH);
        assert_eq!(Qos::SENSOR_DATA.key_string(), "2::,5:,:,:,,");
        assert_eq!(Qos::DEFAULT.key_string(), "::,10:,:,:,,");
        let latched = Qos {
            durability: Durability::TransientLocal,
            depth: 1,
            ..Qos::DEFAULT
        };
        assert_eq!(latched.key_string(), ":1:,1:,:,:,,");
        let all = Qos {
            history: History::KeepAll,
            depth: 42,
            ..Qos::DEFAULT
        };
        assert_eq!(all.key_string(), "::2,:,:,:,,");
        let zero = Qos {
            depth: 0,
            ..Qos::SENSOR_DATA
        };
        assert_eq!(zero.key_string(), "2::,:,:,:,,");
    }

    #[test]
    fn tokens_match_the_rmw_zenoh_layout() {
        let n = node();
        assert_eq!(
            n.token(),
            "@ros2_lv/0/4e1c8d3b2a0f9e7d6c5b4a3928170615/0/0/NN/%/%/gpcd"
        );
        let sub = endpoint(EntityKind::Subscription, 1, "/points_raw", true);
        assert_eq!(
            n.endpoint_token(&sub).unwrap(),
            format!(
                "@ros2_lv/0/{ZID}/0/1/MS/%/%/gpcd/%points_raw/\
                 sensor_msgs::msg::dds_::PointCloud2_/{HASH}/2::,5:,:,:,,/backends:cpu:"
            )
        );
        let publ = endpoint(EntityKind::Publisher, 2, "points_denoised", false);
        assert_eq!(
            n.endpoint_token(&publ).unwrap(),
            format!(
                "@ros2_lv/0/{ZID}/0/2/MP/%/%/gpcd/%points_denoised/\
                 sensor_msgs::msg::dds_::PointCloud2_/{HASH}/2::,5:,:,:,,"
            )
        );
        // A namespaced node in another domain, nested topic, Humble hash, default QoS.
        let v = GraphNode::new(42, ZID, 3, "/", "/vehicle_a/perception", "gpcd_box_1").unwrap();
        assert_eq!(
            v.token(),
            format!("@ros2_lv/42/{ZID}/3/3/NN/%/%vehicle_a%perception/gpcd_box_1")
        );
        let humble = Endpoint {
            key: TopicKey::pointcloud2(42, "/vehicle_a/lidar/points")
                .unwrap()
                .with_hash(HUMBLE_TYPE_HASH),
            qos: Qos::DEFAULT,
            ..endpoint(EntityKind::Publisher, 9, "/x", false)
        };
        assert_eq!(
            v.endpoint_token(&humble).unwrap(),
            format!(
                "@ros2_lv/42/{ZID}/3/9/MP/%/%vehicle_a%perception/gpcd_box_1/\
                 %vehicle_a%lidar%points/sensor_msgs::msg::dds_::PointCloud2_/\
                 TypeHashNotSupported/::,10:,:,:,,"
            )
        );
        // The topic's domain must be the node's; a node is no endpoint.
        assert!(v.endpoint_token(&sub).is_err());
        let nn = Endpoint {
            kind: EntityKind::Node,
            ..sub.clone()
        };
        assert!(n.endpoint_token(&nn).is_err());
    }

    #[test]
    fn gids_are_xxh3_128_of_the_token_low_half_first() {
        // Reference values from the system's libxxhash 0.8.1 (XXH3_128bits), the GID bytes
        // being low64 then high64, little-endian, as rmw_zenoh's memcpy lays them out.
        let hex = |g: [u8; 16]| g.iter().map(|b| format!("{b:02x}")).collect::<String>();
        assert_eq!(hex(gid("")), "7f498d4624c30160d8984701d306aa99");
        let n = node();
        assert_eq!(hex(gid(&n.token())), "2262afbb03f1ec9981061edec2f13353");
        let sub = n
            .endpoint_token(&endpoint(EntityKind::Subscription, 1, "/points_raw", true))
            .unwrap();
        assert_eq!(sub.len(), 207);
        assert_eq!(hex(gid(&sub)), "a8808dd92d2df57d7abbb4d23e54210b");
        let publ = n
            .endpoint_token(&endpoint(
                EntityKind::Publisher,
                2,
                "/points_denoised",
                false,
            ))
            .unwrap();
        assert_eq!(hex(gid(&publ)), "1af15217442c435948024f516f3608f8");
        // Over 240 bytes: XXH3's long-input path.
        let v = GraphNode::new(42, ZID, 0, "/", "/vehicle_a/perception", "gpcd_box_1").unwrap();
        let long = v
            .endpoint_token(&Endpoint {
                key: TopicKey::pointcloud2(
                    42,
                    "/vehicle_a/perception/lidar/front_left/points_denoised",
                )
                .unwrap(),
                qos: Qos::DEFAULT,
                ..endpoint(EntityKind::Publisher, 7, "/x", false)
            })
            .unwrap();
        assert_eq!(long.len(), 263);
        assert_eq!(hex(gid(&long)), "b1b671544c89d7c22e2721dc10b00708");
    }

    #[test]
    fn names_are_checked_and_labels_become_node_names() {
        for good in ["/", "/a", "/robot_1/sensors", "/_x"] {
            check_absolute_name("ns", good).unwrap();
        }
        for bad in ["", "a", "/a/", "//", "/1a", "/a b", "/a/*"] {
            assert!(check_absolute_name("ns", bad).is_err(), "{bad:?}");
        }
        assert!(check_node_name("gpcd_1").is_ok());
        for bad in ["", "1gpcd", "gpcd-a", "a/b"] {
            assert!(check_node_name(bad).is_err(), "{bad:?}");
        }
        assert_eq!(node_name_from("gpcd-box.a"), "gpcd_box_a");
        assert_eq!(node_name_from("2box"), "_2box");
        assert_eq!(node_name_from(""), "_");
        assert!(GraphNode::new(0, "xyz", 0, "/", "/", "n").is_err());
        assert!(GraphNode::new(0, ZID, 0, "/", "ns", "n").is_err());
    }

    #[test]
    fn cpu_buffer_keys_wrap_and_unwrap_the_data_key() {
        let k = TopicKey::pointcloud2(0, "/points_raw").unwrap().key_expr();
        let b = cpu_buffer_key(&k);
        assert_eq!(b, format!("{k}/_buf_cpu"));
        assert_eq!(data_key_of(&b), k);
        assert_eq!(data_key_of(&k), k);
        assert_eq!(data_key_of("_buf_cpu"), "_buf_cpu");
    }
}
