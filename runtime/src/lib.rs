//! # MosaicIMU Edge runtime
//!
//! Turns a live 200 Hz IMU stream into a pose estimate with the MosaicIMU network and a
//! history-aware clone-window EKF. Data flows one way:
//!
//! ```text
//! IMU source -> wire decoder -> ring buffer (sample + filter attitude)
//!            -> window in L0 (yaw of first sample removed) -> ONNX graphs (encoder, router, head,
//!               optional adapter) -> dense velocity + variance -> segment observations -> EKF -> pose
//! ```
//!
//! Everything on the real-time path owns its memory from construction: after
//! initialisation no heap allocation happens per sample or per window.
//!
//! The network can run inline at the window-boundary sample ([`pipeline::Pipeline`] with a model)
//! or on a worker thread of its own ([`inference_worker::InferenceWorker`], pipeline in
//! external-velocity mode), which keeps the real-time thread's per-sample work to the filter.
//!
//! The `std` feature (default) adds ONNX Runtime sessions, model bundles and files. Without it the
//! crate is `no_std`: [`imu`], [`geometry`], [`resample`], [`units`], [`ring`], [`ekf`] and
//! [`wire`] build for a microcontroller.
#![cfg_attr(not(feature = "std"), no_std)]
#![deny(unsafe_code)]

pub mod ekf;
pub mod error;
pub mod geometry;
pub mod imu;
pub mod resample;
pub mod ring;
pub mod units;
pub mod wire;

#[cfg(feature = "std")]
pub mod adapt;
#[cfg(feature = "std")]
pub mod bundle;
#[cfg(feature = "std")]
pub mod checkpoint;
#[cfg(feature = "std")]
#[doc(hidden)]
pub mod fuzzing;
#[cfg(feature = "std")]
pub mod inference_worker;
#[cfg(feature = "std")]
pub mod metrics;
#[cfg(feature = "std")]
pub mod model;
#[cfg(feature = "std")]
pub mod onnx;
#[cfg(feature = "std")]
pub mod pipeline;
#[cfg(feature = "std")]
pub mod sequence;

pub use error::Error;
