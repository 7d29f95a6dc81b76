//! comedilib, loaded when the plant starts (`libloading`), so that building and testing the
//! stack never need it and a PC without it gets one clear line instead of a loader error.
//! Only the calls of [`Daq`] are looked up; their C signatures are comedilib's
//! (`comedilib.h`, with `lsampl_t` = `unsigned int`).

use super::daq::{ChannelAt, Daq, DaqError, PhysRange, SubdeviceType};
use super::scale::Unit;
use super::OpenError;
use libloading::Library;
use std::ffi::{c_char, c_int, c_uint, c_void, CStr, CString};
use std::ptr::NonNull;

/// comedilib's `comedi_range`.
#[repr(C)]
struct CRange {
    min: f64,
    max: f64,
    unit: c_uint,
}

type Handle = *mut c_void;

/// The function pointers, copied out of the library; valid while [`LibComedi::_lib`] is loaded.
struct Api {
    open: unsafe extern "C" fn(*const c_char) -> Handle,
    close: unsafe extern "C" fn(Handle) -> c_int,
    n_subdevices: unsafe extern "C" fn(Handle) -> c_int,
    subdevice_type: unsafe extern "C" fn(Handle, c_uint) -> c_int,
    n_channels: unsafe extern "C" fn(Handle, c_uint) -> c_int,
    maxdata: unsafe extern "C" fn(Handle, c_uint, c_uint) -> c_uint,
    n_ranges: unsafe extern "C" fn(Handle, c_uint, c_uint) -> c_int,
    range: unsafe extern "C" fn(Handle, c_uint, c_uint, c_uint) -> *const CRange,
    data_read: unsafe extern "C" fn(Handle, c_uint, c_uint, c_uint, c_uint, *mut c_uint) -> c_int,
    data_write: unsafe extern "C" fn(Handle, c_uint, c_uint, c_uint, c_uint, c_uint) -> c_int,
    errno: unsafe extern "C" fn() -> c_int,
    strerror: unsafe extern "C" fn(c_int) -> *const c_char,
}

/// An open comedi device. Closed on drop, before the library is unloaded (field order).
pub struct LibComedi {
    api: Api,
    handle: NonNull<c_void>,
    _lib: Library,
}

impl LibComedi {
    /// Loads `library` and opens `device`.
    pub fn open(library: &str, device: &str) -> Result<Self, OpenError> {
        // SAFETY: loading comedilib runs its initialisers, which only set up its own state.
        let lib = unsafe { Library::new(library) }.map_err(|e| OpenError::Library {
            library: library.to_string(),
            reason: e.to_string(),
        })?;
        let api = Api::load(&lib, library)?;
        let path = CString::new(device).map_err(|_| OpenError::Device {
            device: device.to_string(),
            reason: "the path contains a NUL byte".into(),
        })?;
        // SAFETY: `path` is a NUL-terminated string that outlives the call.
        let h = unsafe { (api.open)(path.as_ptr()) };
        let Some(handle) = NonNull::new(h) else {
            // SAFETY: plain calls without arguments that point anywhere.
            let reason = unsafe { text((api.strerror)((api.errno)())) };
            return Err(OpenError::Device {
                device: device.to_string(),
                reason,
            });
        };
        Ok(Self {
            api,
            handle,
            _lib: lib,
        })
    }

    fn h(&self) -> Handle {
        self.handle.as_ptr()
    }

    fn fail(&self, call: &'static str) -> DaqError {
        // SAFETY: no arguments.
        let errno = unsafe { (self.api.errno)() };
        DaqError { call, errno }
    }

    /// A non-negative count, or the error.
    fn count(&self, call: &'static str, r: c_int) -> Result<u32, DaqError> {
        u32::try_from(r).map_err(|_| self.fail(call))
    }
}

/// A C string from comedilib (static storage), as text.
///
/// # Safety
/// `p` is null or points to a NUL-terminated string.
unsafe fn text(p: *const c_char) -> String {
    if p.is_null() {
        "unknown error".into()
    } else {
        CStr::from_ptr(p).to_string_lossy().into_owned()
    }
}

impl Api {
    fn load(lib: &Library, library: &str) -> Result<Self, OpenError> {
        macro_rules! sym {
            ($name:literal) => {{
                // SAFETY: the type is the function's signature in comedilib.h; the pointer
                // is used only while `lib` is loaded (it lives in the same LibComedi).
                let s = unsafe { lib.get(concat!($name, "\0").as_bytes()) }.map_err(|e| {
                    OpenError::Symbol {
                        library: library.to_string(),
                        symbol: $name,
                        reason: e.to_string(),
                    }
                })?;
                *s
            }};
        }
        Ok(Self {
            open: sym!("comedi_open"),
            close: sym!("comedi_close"),
            n_subdevices: sym!("comedi_get_n_subdevices"),
            subdevice_type: sym!("comedi_get_subdevice_type"),
            n_channels: sym!("comedi_get_n_channels"),
            maxdata: sym!("comedi_get_maxdata"),
            n_ranges: sym!("comedi_get_n_ranges"),
            range: sym!("comedi_get_range"),
            data_read: sym!("comedi_data_read"),
            data_write: sym!("comedi_data_write"),
            errno: sym!("comedi_errno"),
            strerror: sym!("comedi_strerror"),
        })
    }
}

// SAFETY (all calls below): `self.h()` is the handle comedi_open returned, open until drop;
// every other argument is a plain integer or points to a local that outlives the call.
impl Daq for LibComedi {
    fn n_subdevices(&self) -> Result<u32, DaqError> {
        let r = unsafe { (self.api.n_subdevices)(self.h()) };
        self.count("comedi_get_n_subdevices", r)
    }
    fn subdevice_type(&self, subdevice: u32) -> Result<SubdeviceType, DaqError> {
        let r = unsafe { (self.api.subdevice_type)(self.h(), subdevice) };
        if r < 0 {
            return Err(self.fail("comedi_get_subdevice_type"));
        }
        Ok(SubdeviceType::from_code(r))
    }
    fn n_channels(&self, subdevice: u32) -> Result<u32, DaqError> {
        let r = unsafe { (self.api.n_channels)(self.h(), subdevice) };
        self.count("comedi_get_n_channels", r)
    }
    fn maxdata(&self, subdevice: u32, channel: u32) -> Result<u32, DaqError> {
        match unsafe { (self.api.maxdata)(self.h(), subdevice, channel) } {
            0 => Err(self.fail("comedi_get_maxdata")),
            m => Ok(m),
        }
    }
    fn n_ranges(&self, subdevice: u32, channel: u32) -> Result<u32, DaqError> {
        let r = unsafe { (self.api.n_ranges)(self.h(), subdevice, channel) };
        self.count("comedi_get_n_ranges", r)
    }
    fn range(&self, subdevice: u32, channel: u32, range: u32) -> Result<PhysRange, DaqError> {
        let p = unsafe { (self.api.range)(self.h(), subdevice, channel, range) };
        // SAFETY: non-null, it points into the device's range table, alive until close.
        let r = unsafe { p.as_ref() }.ok_or_else(|| self.fail("comedi_get_range"))?;
        Ok(PhysRange {
            min: r.min,
            max: r.max,
            unit: Unit::from_code(r.unit),
        })
    }
    fn read(&mut self, at: ChannelAt) -> Result<u32, DaqError> {
        let mut v: c_uint = 0;
        let r = unsafe {
            (self.api.data_read)(
                self.h(),
                at.subdevice,
                at.channel,
                at.range,
                at.aref,
                &mut v,
            )
        };
        if r < 0 {
            return Err(self.fail("comedi_data_read"));
        }
        Ok(v)
    }
    fn write(&mut self, at: ChannelAt, raw: u32) -> Result<(), DaqError> {
        let r = unsafe {
            (self.api.data_write)(self.h(), at.subdevice, at.channel, at.range, at.aref, raw)
        };
        if r < 0 {
            return Err(self.fail("comedi_data_write"));
        }
        Ok(())
    }
    fn describe(&self, e: DaqError) -> String {
        // SAFETY: comedi_strerror returns a static string for any number.
        unsafe { text((self.api.strerror)(e.errno)) }
    }
}

impl Drop for LibComedi {
    fn drop(&mut self) {
        // SAFETY: the handle is open and is not used after this.
        unsafe { (self.api.close)(self.h()) };
    }
}
