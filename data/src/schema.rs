//! The message schemas: `foxglove.PointCloud` (from the `foxglove` crate, with its published descriptor set) and
//! the project's own `afro.Vector`, `afro.Scalar` and `afro.Flag`.
//!
//! Why protobuf and not JSON for the small typed messages: a `repeated float` is packed (4 bytes a value, bit
//! exact) where JSON spends 8-12 characters on a decimal rendering that has to be printed and parsed with care
//! to round-trip an f32; every channel of the file then shares one encoding and one decoder (`protobuf`), and
//! Foxglove plots protobuf fields (`/reward.data`) as readily as JSON ones.
//!
//! The `afro` messages are described by this file, shipped in each schema record as a serialized
//! `FileDescriptorSet` (built below with `prost-types`):
//!
//! ```proto
//! syntax = "proto3";
//! package afro;
//! message Vector { repeated float data = 1; }  // packed
//! message Scalar { float data = 1; }
//! message Flag   { bool data = 1; }
//! ```

use foxglove::schemas::{
    packed_element_field::NumericType, PackedElementField, PointCloud, Pose, Quaternion, Timestamp,
};
use foxglove::Encode;
use prost_types::{
    field_descriptor_proto, DescriptorProto, FieldDescriptorProto, FileDescriptorProto, FileDescriptorSet,
};

/// Schema and message encoding of every channel.
pub const ENCODING: &str = "protobuf";
/// Schema name of `/point_cloud`.
pub const POINT_CLOUD_SCHEMA: &str = "foxglove.PointCloud";
/// Schema name of `/agent_pos` and `/action`.
pub const VECTOR_SCHEMA: &str = "afro.Vector";
/// Schema name of `/reward`.
pub const SCALAR_SCHEMA: &str = "afro.Scalar";
/// Schema name of `/success`.
pub const FLAG_SCHEMA: &str = "afro.Flag";
/// The `.proto` file name the `afro` messages are declared in (inside the descriptor set).
pub const AFRO_PROTO_FILE: &str = "afro/data.proto";
/// Bytes between consecutive points of a cloud: x, y, z as little-endian f32.
pub const POINT_STRIDE: u32 = 12;

/// `afro.Vector`: the agent position and the action of one step.
#[derive(Clone, PartialEq, prost::Message)]
pub struct Vector {
    #[prost(float, repeated, tag = "1")]
    pub data: Vec<f32>,
}

/// `afro.Scalar`: the reward of one step.
#[derive(Clone, PartialEq, prost::Message)]
pub struct Scalar {
    #[prost(float, tag = "1")]
    pub data: f32,
}

/// `afro.Flag`: whether the task counted as solved at this step.
#[derive(Clone, PartialEq, prost::Message)]
pub struct Flag {
    #[prost(bool, tag = "1")]
    pub data: bool,
}

/// The serialized `FileDescriptorSet` of `afro/data.proto` (schema data of the three `afro` schemas).
pub fn afro_descriptor_set() -> Vec<u8> {
    use prost::Message;
    fn field(
        name: &str,
        ty: field_descriptor_proto::Type,
        label: field_descriptor_proto::Label,
    ) -> FieldDescriptorProto {
        FieldDescriptorProto {
            name: Some(name.to_string()),
            number: Some(1),
            label: Some(label as i32),
            r#type: Some(ty as i32),
            json_name: Some(name.to_string()),
            ..Default::default()
        }
    }
    fn message(name: &str, f: FieldDescriptorProto) -> DescriptorProto {
        DescriptorProto { name: Some(name.to_string()), field: vec![f], ..Default::default() }
    }
    use field_descriptor_proto::{Label, Type};
    let file = FileDescriptorProto {
        name: Some(AFRO_PROTO_FILE.to_string()),
        package: Some("afro".to_string()),
        message_type: vec![
            message("Vector", field("data", Type::Float, Label::Repeated)),
            message("Scalar", field("data", Type::Float, Label::Optional)),
            message("Flag", field("data", Type::Bool, Label::Optional)),
        ],
        syntax: Some("proto3".to_string()),
        ..Default::default()
    };
    FileDescriptorSet { file: vec![file] }.encode_to_vec()
}

/// The serialized `FileDescriptorSet` of foxglove's `PointCloud.proto` and its imports (Timestamp, Pose,
/// Vector3, Quaternion, PackedElementField), as the `foxglove` crate publishes it.
pub fn point_cloud_descriptor_set() -> Vec<u8> {
    let schema = <PointCloud as Encode>::get_schema().expect("foxglove.PointCloud has a schema");
    debug_assert_eq!(schema.name, POINT_CLOUD_SCHEMA);
    debug_assert_eq!(schema.encoding, ENCODING);
    schema.data.into_owned()
}

/// The x, y, z fields (FLOAT32 at offsets 0, 4, 8) of every cloud in the format.
fn xyz_fields() -> Vec<PackedElementField> {
    ["x", "y", "z"]
        .iter()
        .enumerate()
        .map(|(i, n)| PackedElementField {
            name: n.to_string(),
            offset: 4 * i as u32,
            r#type: NumericType::Float32 as i32,
        })
        .collect()
}

/// Encodes one step's cloud as a `foxglove.PointCloud` at time `nanos`, in `frame_id`, identity pose.
pub fn encode_point_cloud(points: &[[f32; 3]], nanos: u64, frame_id: &str, out: &mut Vec<u8>) {
    let mut data = Vec::with_capacity(points.len() * POINT_STRIDE as usize);
    for p in points {
        for c in p {
            data.extend_from_slice(&c.to_le_bytes());
        }
    }
    let msg = PointCloud {
        timestamp: Some(Timestamp::new((nanos / 1_000_000_000) as u32, (nanos % 1_000_000_000) as u32)),
        frame_id: frame_id.to_string(),
        pose: Some(Pose {
            position: Some(Default::default()),
            orientation: Some(Quaternion { x: 0.0, y: 0.0, z: 0.0, w: 1.0 }),
        }),
        point_stride: POINT_STRIDE,
        fields: xyz_fields(),
        data: data.into(),
    };
    out.clear();
    prost::Message::encode(&msg, out).expect("a Vec grows as needed");
}

/// Decodes a `foxglove.PointCloud` of this format (x, y, z FLOAT32 at 0, 4, 8, stride 12) and appends its
/// coordinates to `out`; returns the number of points, or a one-line reason.
pub fn decode_point_cloud(bytes: &[u8], out: &mut Vec<f32>) -> Result<usize, String> {
    use prost::Message;
    let msg = PointCloud::decode(bytes).map_err(|e| format!("cannot decode foxglove.PointCloud: {e}"))?;
    if msg.point_stride != POINT_STRIDE || msg.fields != xyz_fields() {
        let fields: Vec<String> =
            msg.fields.iter().map(|f| format!("{}@{}:type{}", f.name, f.offset, f.r#type)).collect();
        return Err(format!(
            "unsupported point layout (point_stride {}, fields [{}]); this format stores x, y, z as FLOAT32 at \
             offsets 0, 4, 8 with point_stride 12",
            msg.point_stride,
            fields.join(", ")
        ));
    }
    if msg.data.len() % POINT_STRIDE as usize != 0 {
        return Err(format!("point data of {} bytes is not a whole number of 12-byte points", msg.data.len()));
    }
    out.extend(msg.data.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])));
    Ok(msg.data.len() / POINT_STRIDE as usize)
}
