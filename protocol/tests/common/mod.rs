//! Helpers shared by the frame tests: an allocation tracker, a minimal MessagePack writer that is
//! independent of rmp-serde (frames built the way a client following protocol/README.md would
//! build them), and a realistic Foundry-VLA request.
//!
//! The tracker wraps the system allocator and records the largest single allocation per thread,
//! so a test can assert that a frame declaring a huge tensor, list or shape fails before anything
//! of that size is allocated. Each test binary that declares `mod common;` installs it.

#![allow(dead_code)]

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

use vla_mesh_protocol::messages::tensor_names;
use vla_mesh_protocol::*;

pub struct TrackingAlloc;

thread_local! {
    static LARGEST_ALLOC: Cell<usize> = const { Cell::new(0) };
}

pub fn note_alloc(size: usize) {
    let _ = LARGEST_ALLOC.try_with(|m| m.set(m.get().max(size)));
}

// SAFETY: forwards every call to the system allocator unchanged; only records sizes.
unsafe impl GlobalAlloc for TrackingAlloc {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        note_alloc(layout.size());
        unsafe { System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        note_alloc(layout.size());
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        note_alloc(new_size);
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static ALLOC: TrackingAlloc = TrackingAlloc;

/// Runs `f` and returns its result with the largest single allocation it made on this thread.
pub fn largest_alloc_during<T>(f: impl FnOnce() -> T) -> (T, usize) {
    LARGEST_ALLOC.with(|m| m.set(0));
    let out = f();
    (out, LARGEST_ALLOC.with(|m| m.get()))
}

// ---------------------------------------------------------------------------------------------
// A minimal MessagePack writer, independent of rmp-serde, for frames built the way a Python
// client following protocol/README.md would build them.

#[derive(Default)]
pub struct Mp(pub Vec<u8>);

impl Mp {
    pub fn map(&mut self, n: u32) -> &mut Self {
        if n < 16 {
            self.0.push(0x80 | n as u8);
        } else {
            self.0.push(0xdf);
            self.0.extend_from_slice(&n.to_be_bytes());
        }
        self
    }
    pub fn arr(&mut self, n: u32) -> &mut Self {
        if n < 16 {
            self.0.push(0x90 | n as u8);
        } else {
            self.0.push(0xdd);
            self.0.extend_from_slice(&n.to_be_bytes());
        }
        self
    }
    pub fn str(&mut self, s: &str) -> &mut Self {
        if s.len() < 32 {
            self.0.push(0xa0 | s.len() as u8);
        } else {
            self.0.push(0xdb);
            self.0.extend_from_slice(&(s.len() as u32).to_be_bytes());
        }
        self.0.extend_from_slice(s.as_bytes());
        self
    }
    pub fn uint(&mut self, v: u64) -> &mut Self {
        if v < 128 {
            self.0.push(v as u8);
        } else {
            self.0.push(0xcf);
            self.0.extend_from_slice(&v.to_be_bytes());
        }
        self
    }
    pub fn f64(&mut self, v: f64) -> &mut Self {
        self.0.push(0xcb);
        self.0.extend_from_slice(&v.to_be_bytes());
        self
    }
    pub fn nil(&mut self) -> &mut Self {
        self.0.push(0xc0);
        self
    }
}

pub fn frame_of(header: &[u8], payload: &[u8]) -> Vec<u8> {
    let mut f = b"VLAM".to_vec();
    f.extend_from_slice(&1u16.to_le_bytes());
    f.extend_from_slice(&(header.len() as u32).to_le_bytes());
    f.extend_from_slice(header);
    f.extend_from_slice(payload);
    f
}

/// An InferRequest body map, as a Python dict would be packed.
pub fn write_request_body(mp: &mut Mp) {
    mp.map(7)
        .str("model")
        .str("m")
        .str("robot_id")
        .str("r")
        .str("request_id")
        .uint(5)
        .str("timeout_ms")
        .uint(200)
        .str("noise_seed")
        .nil()
        .str("task_id")
        .uint(3)
        .str("instruction")
        .nil();
}

pub struct Entry<'a> {
    pub name: &'a str,
    pub dtype: &'a str,
    pub shape: &'a [u64],
    pub offset: u64,
    pub nbytes: u64,
}

pub fn write_entry(mp: &mut Mp, e: &Entry<'_>) {
    mp.map(5).str("name").str(e.name).str("dtype").str(e.dtype);
    mp.str("shape").arr(e.shape.len() as u32);
    for &d in e.shape {
        mp.uint(d);
    }
    mp.str("offset").uint(e.offset).str("nbytes").uint(e.nbytes);
}

/// A hand-built InferRequest frame with the given tensor entries and payload.
pub fn request_frame(entries: &[Entry<'_>], payload: &[u8]) -> Vec<u8> {
    let mut mp = Mp::default();
    mp.map(3).str("kind").str("infer_request").str("body");
    write_request_body(&mut mp);
    mp.str("tensors").arr(entries.len() as u32);
    for e in entries {
        write_entry(&mut mp, e);
    }
    frame_of(&mp.0, payload)
}

pub fn decode_request(frame: &[u8]) -> Result<(InferRequest, Vec<WireTensor>), ProtocolError> {
    decode::<InferRequest>(frame, &Limits::default())
}

pub fn err_of(frame: &[u8]) -> ProtocolError {
    match decode_request(frame) {
        Ok(_) => panic!("hostile frame was accepted"),
        Err(e) => e,
    }
}

// ---------------------------------------------------------------------------------------------
// Round trips.

pub fn ramp(n: usize, scale: f32) -> Vec<f32> {
    (0..n).map(|i| (i as f32 * 0.37).sin() * scale).collect()
}

pub fn foundry_request() -> (InferRequest, Vec<WireTensor>) {
    let body = InferRequest {
        model: "foundry-vla-1.7b".into(),
        robot_id: "robot-17".into(),
        request_id: u64::MAX - 3,
        timeout_ms: 250,
        noise_seed: Some(42),
        task_id: None,
        instruction: Some("put the cup on the plate".into()),
    };
    let tensors = vec![
        WireTensor::from_f32_as_bf16(tensor_names::IMAGES, vec![2, 3, 4, 4], &ramp(96, 1.0))
            .unwrap(),
        WireTensor::from_i64(tensor_names::INPUT_IDS, vec![5], &[1, 49190, 49190, 7, -1]).unwrap(),
        WireTensor::from_f32(tensor_names::PROPRIO, vec![3, 18], &ramp(54, 2.0)).unwrap(),
        WireTensor::from_f32(tensor_names::PAST_ACTIONS, vec![2, 20], &ramp(40, 0.5)).unwrap(),
        WireTensor::from_bool(tensor_names::PAST_MASK, vec![2], &[false, true]).unwrap(),
        WireTensor::from_f32(tensor_names::NOISE, vec![11, 20], &ramp(220, 1.0)).unwrap(),
    ];
    (body, tensors)
}
